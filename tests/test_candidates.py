"""Candidate pairs: recorded requests, seeded candidates, IK validity, the energy and margin filters,
and the safetensors + JSON files."""

from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from bicpo_wbc.runtime.bundle import Bundle
from bicpo_wbc.runtime.costs import continuation_costs
from bicpo_wbc.runtime.executor import AsyncExecutor, RandomDelay
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from bicpo_wbc.runtime.rollout import HandoffRollout
from bicpo_wbc.runtime.source import policy_ik_config
from bicpo_wbc.sim import all_tasks, make_scene, scene_observer
from bicpo_wbc.train.candidates import (
    CandidateConfig,
    PreferencePairs,
    energy_draws,
    map_candidate,
    rank_candidates,
    sample_candidates,
    seeded_noise,
)
from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer
from bicpo_wbc.train.requests import CandidateError, RecordingSource, RequestBuffer, record_requests
from controllers.ik import ChunkIK
from controllers.task_space import task_space_chunk
from controllers.timing import ServoState
from policies.base import INPUT_FIELDS, PolicyBatch

TINY = ModelSize(d_model=32, heads=2, layers=1)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tokenizer():
    return suite_tokenizer("panda")


@pytest.fixture(scope="module")
def ik(panda):
    return ChunkIK(panda)


def tight_normalizer(robot) -> Normalizer:
    """Task-space actions centered on the home pose with mm-scale spread: an untrained policy's
    chunks (normalized entries of order 1) stay reachable, as a trained policy's would."""
    n = robot.spec.n
    home = task_space_chunk(robot, robot.spec.home[None])[0]
    std = np.r_[[0.005] * 3, [0.01] * 6, [0.001]]
    return Normalizer(home, std, np.zeros(2 * n), np.ones(2 * n), robot.spec.home, np.ones(n))


def synthetic_requests(robot, layout: PairLayout, vocab_size: int, R: int = 5, seed: int = 0) -> RequestBuffer:
    """R requests at rest at home: random observations, outgoing commands drifting from home over
    k in {3, 4, 5} cycles, their rolled handoff features and q_{r+k}."""
    rng = np.random.default_rng(seed)
    spec, rollout = robot.spec, HandoffRollout(robot)
    n, T, H, L = spec.n, layout.history, layout.horizon, layout.max_instruction
    outgoing, handoff_q, features, delay = [], [], [], []
    for _ in range(R):
        k = int(rng.choice(layout.delays))
        drift = np.r_[rng.normal(scale=0.003, size=n - 1), 0.0]
        commands = spec.home + np.arange(1, k + 1)[:, None] * drift
        rolled = rollout.roll(ServoState.at_rest(spec.home), commands)
        outgoing.append(commands[-2:])
        handoff_q.append(rolled.handoff.q)
        features.append(rolled.features)
        delay.append(k)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return RequestBuffer(
        instruction=rng.integers(0, vocab_size, (R, L)),
        instruction_mask=np.ones((R, L), bool),
        visual=f32(R, T, 8, 24),
        visual_mask=np.ones((R, T, 8), bool),
        proprio=f32(R, T, 2 * n),
        executed=f32(R, T, n),
        history_mask=np.ones((R, T), bool),
        handoff=np.array(features, np.float32),
        prefix=f32(R, H, 10),
        delay=np.array(delay, np.int64),
        outgoing=np.array(outgoing),
        handoff_q=np.array(handoff_q),
        cycle=8 * np.arange(R, dtype=np.int64),
        episode=np.zeros(R, np.int64),
        alignment=layout.alignment,
        action_space=layout.action_space,
    )


@pytest.fixture(scope="module")
def setup(panda, tokenizer):
    """A tiny BICPO-VLA, its requests and N = 4 candidates per request."""
    torch.manual_seed(0)
    layout = PairLayout()
    policy = make_policy("bicpo", panda, layout, tokenizer, TINY)
    requests = synthetic_requests(panda, layout, tokenizer.vocab_size)
    config = CandidateConfig(candidates=4, margin=1e-6, margin_scale=1e-3, pairs_per_request=6)
    return policy, requests, sample_candidates(policy, requests, config), tight_normalizer(panda)


def test_candidates_are_seeded_and_their_energies_recompute(setup):
    policy, requests, candidates, _ = setup
    R, N, H, d_a = candidates.chunks.shape
    assert (R, N) == (len(requests), 4) and len(np.unique(candidates.seeds)) == R * N
    again = sample_candidates(policy, requests, candidates.config)
    np.testing.assert_array_equal(again.chunks, candidates.chunks)
    r, j = 2, 3
    with torch.no_grad():
        condition = policy.condition(requests.batch(np.array([r])))
        chunk = policy.sample(condition, noise=seeded_noise(int(candidates.seeds[r, j]), H, d_a)[None])
        taus = policy.sampling_times()
        tau, noise = energy_draws(candidates.config.seed, r, candidates.config.energy_draws, H, d_a, taus)
        energy = torch.stack([policy.energy(condition, chunk, t[None], e[None]) for t, e in zip(tau, noise)]).mean()
    np.testing.assert_allclose(chunk[0].numpy(), candidates.chunks[r, j], atol=1e-5)
    np.testing.assert_allclose(energy.item(), candidates.energies[r, j], rtol=1e-5)
    assert not np.allclose(candidates.chunks[r, 0], candidates.chunks[r, 1])  # different noise, one condition
    assert candidates.energy_taus == policy.sampling_times() and sorted(tau.tolist()) == sorted(taus * 2)


def test_invalid_candidates_are_dropped(setup, ik):
    policy, requests, candidates, normalizer = setup
    chunks = candidates.chunks.copy()
    chunks[0, 1, 5, 2] = np.nan  # non-finite
    chunks[1, 2, :, 0] += 2.0 / normalizer.action_std[0]  # every waypoint 2 m away: unreachable
    assert map_candidate(ik, requests, 1, chunks[1, 2], normalizer) is None
    assert map_candidate(ik, requests, 1, chunks[1, 0], normalizer) is not None
    pairs = rank_candidates(replace(candidates, chunks=chunks), requests, ik, normalizer)
    used = {(r, s) for r, a, b in zip(pairs.request, pairs.preferred_seed, pairs.rejected_seed) for s in (a, b)}
    assert (0, candidates.seeds[0, 1]) not in used and (1, candidates.seeds[1, 2]) not in used
    assert pairs.meta["dropped"]["invalid_candidates"] >= 2
    assert np.isfinite(pairs.preferred).all() and np.isfinite(pairs.rejected).all()


def test_pairs_keep_the_margin_and_prefer_the_lower_cost(setup, ik, panda):
    _, requests, candidates, normalizer = setup
    pairs = rank_candidates(candidates, requests, ik, normalizer)
    config = candidates.config
    assert len(pairs) > 0
    assert np.all(pairs.margin > config.margin) and np.all(pairs.preferred_cost < pairs.rejected_cost)
    np.testing.assert_allclose(pairs.confidence, np.minimum(1.0, pairs.margin / config.margin_scale))
    assert np.all((pairs.confidence > 0) & (pairs.confidence <= 1))
    for p in range(len(pairs)):  # the stored chunks reproduce the stored costs
        r = pairs.request[p]
        for chunk, cost in ((pairs.preferred[p], pairs.preferred_cost[p]), (pairs.rejected[p], pairs.rejected_cost[p])):
            targets = map_candidate(ik, requests, r, chunk, normalizer)
            total = continuation_costs(targets[0], requests.outgoing[r], panda.spec.channel_scales).total
            np.testing.assert_allclose(total, cost, rtol=1e-9)
    strict = replace(candidates, config=replace(config, margin=1e3))
    none = rank_candidates(strict, requests, ik, normalizer)
    assert len(none) == 0 and none.meta["dropped"]["margin_pairs"] > 0


def test_pairs_with_different_reference_energies_are_dropped(setup, ik):
    _, requests, candidates, normalizer = setup
    tight = replace(candidates, config=replace(candidates.config, max_energy_gap=0.0))
    pairs = rank_candidates(tight, requests, ik, normalizer)
    assert len(pairs) == 0 and pairs.meta["dropped"]["energy_gap_pairs"] > 0
    loose = rank_candidates(candidates, requests, ik, normalizer)
    gap = np.abs(loose.preferred_energy - loose.rejected_energy)
    assert np.all(gap <= candidates.config.max_energy_gap * 0.5 * (loose.preferred_energy + loose.rejected_energy))


def test_pairs_and_requests_round_trip_through_files(setup, ik, tmp_path):
    _, requests, candidates, normalizer = setup
    pairs = rank_candidates(candidates, requests, ik, normalizer)
    loaded = PreferencePairs.load(pairs.save(tmp_path / "pairs"))
    assert loaded.meta == pairs.meta
    for name in ("request", "preferred_seed", "preferred", "rejected", "confidence", "rejected_energy"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(pairs, name))
    again = RequestBuffer.load(requests.save(tmp_path / "requests"))
    assert (again.alignment, again.action_space) == (requests.alignment, requests.action_space)
    for name in ("visual_mask", "handoff", "delay", "outgoing", "handoff_q"):
        np.testing.assert_array_equal(getattr(again, name), getattr(requests, name))
        assert getattr(again, name).dtype == getattr(requests, name).dtype
    with pytest.raises(CandidateError, match="format 'bicpo-wbc-requests/1', expected 'bicpo-wbc-preference-pairs/1'"):
        PreferencePairs.load(tmp_path / "requests")
    with pytest.raises(CandidateError, match="meta.json: missing"):
        RequestBuffer.load(tmp_path / "absent")
    with pytest.raises(CandidateError, match="candidates = 1"):
        CandidateConfig(candidates=1)


class _Capture:
    """Forwards to a source and keeps every request and chunk."""

    def __init__(self, source):
        self.source, self.alignment = source, source.alignment
        self.requests, self.chunks = [], []

    def __call__(self, request):
        chunk = self.source(request)
        self.requests.append(request)
        self.chunks.append(chunk)
        return chunk


def test_the_request_buffer_holds_exactly_the_policy_input_fields():
    """RequestBuffer spells its PolicyBatch fields out (a dataclass needs them): they must be
    PolicyBatch's input fields, in order, and no training field."""
    batch_fields = {f.name for f in fields(PolicyBatch)}
    held = tuple(f.name for f in fields(RequestBuffer) if f.name in batch_fields)
    assert held == INPUT_FIELDS and "delay" in held and "target" not in held


def test_recording_source_records_each_request_in_the_executor(panda, tokenizer, ik, tmp_path):
    torch.manual_seed(1)
    layout = PairLayout()
    policy = make_policy("bicpo", panda, layout, tokenizer, TINY)
    scene = make_scene("panda")
    scene.reset(np.random.default_rng(0))
    normalizer = tight_normalizer(panda)
    source = RecordingSource(policy, scene_observer(scene), scene.robot, all_tasks(scene)[0].instruction, tokenizer,
                             normalizer, layout, seed=3, episode=7)  # fmt: skip
    capture = _Capture(source)
    delays = RandomDelay((3, 4, 5), np.random.default_rng(0))
    AsyncExecutor(scene.servo, capture, ik.mapper("task"), delays, horizon=layout.stride).run(3 * layout.stride)
    buffer = source.buffer()
    assert len(buffer) == len(capture.requests) == 3 and source.policy is policy
    for i, request in enumerate(capture.requests):
        assert buffer.delay[i] == request.delay and buffer.cycle[i] == request.cycle and buffer.episode[i] == 7
        np.testing.assert_array_equal(buffer.outgoing[i], request.outgoing[-2:])
        np.testing.assert_array_equal(buffer.handoff_q[i], request.handoff.handoff.q)
        np.testing.assert_allclose(buffer.handoff[i], request.handoff.features.astype(np.float32))
    # the recorded batch is the one the policy sampled from: the same noise gives the same chunk
    generator = torch.Generator().manual_seed(3)
    with torch.no_grad():
        chunk = policy.sample(policy.condition(buffer.batch(np.array([0]))), generator=generator)
    np.testing.assert_allclose(normalizer.unnormalize_actions(chunk[0].double().numpy()), capture.chunks[0], atol=1e-6)
    assert isinstance(buffer.batch(np.array([0, 2])), PolicyBatch)
    both = RequestBuffer.concatenate([buffer, RequestBuffer.load(buffer.save(tmp_path / "b"))])
    assert len(both) == 6


def test_record_requests_runs_a_bundle_on_the_task_suite(panda, tokenizer):
    torch.manual_seed(2)
    layout = PairLayout()
    policy = make_policy("bicpo", panda, layout, tokenizer, TINY)
    bundle = Bundle(robot="panda", kind="bicpo", policy=policy, tokenizer=tokenizer,
                    normalizer=tight_normalizer(panda), layout=layout, handoff_active=True)  # fmt: skip
    seconds = 2 * layout.stride * panda.spec.control_period  # two requests, if the task does not succeed first
    buffer = record_requests(bundle, episodes=2, max_seconds=seconds, seed=4, first=3)
    assert buffer.episode.tolist() == [3, 3, 4, 4] and buffer.cycle.tolist() == [0, 8, 0, 8]
    assert set(buffer.delay.tolist()) <= {3, 4, 5} and buffer.alignment == "handoff"
    again = record_requests(bundle, episodes=1, max_seconds=seconds, seed=4, first=4)  # episode 4 alone: the same
    np.testing.assert_array_equal(again.handoff_q, buffer.handoff_q[2:])
    np.testing.assert_array_equal(again.visual, buffer.visual[2:])
    assert not np.array_equal(buffer.visual[0], buffer.visual[2])  # another scene
    with pytest.raises(CandidateError, match="delays \\(1, 3\\)"):
        record_requests(bundle, episodes=1, max_seconds=seconds, delays=(1, 3))


def test_candidate_energies_on_the_handoff_window_recompute_and_are_recorded(setup, ik):
    policy, requests, _, normalizer = setup
    config = CandidateConfig(candidates=2, margin=1e-6, energy_window=2)
    candidates = sample_candidates(policy, requests, config)
    r, H, d_a = 1, *requests.prefix.shape[1:]
    with torch.no_grad():
        condition = policy.condition(requests.batch(np.array([r])))
        tau, noise = energy_draws(config.seed, r, config.energy_draws, H, d_a, policy.sampling_times())
        chunk = torch.from_numpy(candidates.chunks[r, :1])
        weights = requests.handoff_weights(np.array([r]), 2)
        windowed = torch.stack([policy.energy(condition, chunk, t[None], e[None], weights) for t, e in zip(tau, noise)])
        whole = torch.stack([policy.energy(condition, chunk, t[None], e[None]) for t, e in zip(tau, noise)])
    np.testing.assert_allclose(windowed.mean().item(), candidates.energies[r, 0], rtol=1e-5)
    assert not np.isclose(whole.mean().item(), candidates.energies[r, 0], rtol=1e-3)
    pairs = rank_candidates(candidates, requests, ik, normalizer)
    assert pairs.meta["energy_window"] == 2
    with pytest.raises(CandidateError, match="handoff windows"):
        PreferencePairs.concatenate([pairs, replace(pairs, meta={**pairs.meta, "energy_window": None})],
                                    [len(requests)] * 2)  # fmt: skip


def test_unbounded_ranking_scores_the_ik_path_before_its_stream_bound(setup, panda):
    """`rank_unbounded` ranks by the first target the IK maps without its stream bound: the
    stored costs reproduce from that mapping, which differs from the bounded one where the
    bound bends a candidate toward the command stream."""
    _, requests, candidates, normalizer = setup
    bounded_ik = ChunkIK(panda, policy_ik_config("panda"))
    assert bounded_ik.config.stream_acceleration is not None
    pairs = rank_candidates(replace(candidates, config=replace(candidates.config, rank_unbounded=True)), requests,
                            bounded_ik, normalizer)  # fmt: skip
    assert len(pairs) > 0
    for p in range(len(pairs)):
        r = pairs.request[p]
        targets = map_candidate(bounded_ik, requests, r, pairs.preferred[p], normalizer, bounded=False)
        total = continuation_costs(targets[0], requests.outgoing[r], panda.spec.channel_scales).total
        np.testing.assert_allclose(total, pairs.preferred_cost[p], rtol=1e-9)
    bent = 0
    for r in range(len(requests)):
        for j in range(candidates.chunks.shape[1]):
            free = map_candidate(bounded_ik, requests, r, candidates.chunks[r, j], normalizer, bounded=False)
            held = map_candidate(bounded_ik, requests, r, candidates.chunks[r, j], normalizer)
            if free is not None and held is not None and not np.allclose(free, held):
                bent += 1
    assert bent > 0
