"""Reference-relative Flow-DPO and chosen-only SFT: the loss by hand, Delta = 0 at the start, the
parameters each policy kind may change, and short runs that move the policy the intended way."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from torch import nn

import robots
from bicpo_wbc.runtime.bundle import Bundle, load_bundle, save_bundle
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from bicpo_wbc.train.batches import Frames, Pairs
from bicpo_wbc.train.candidates import CandidateConfig, PreferencePairs, build_preference_pairs
from bicpo_wbc.train.dpo import (
    DPOConfig,
    DPOError,
    EnergyDraws,
    PairBatch,
    dpo_terms,
    draw_energy_samples,
    evaluate_delta,
    frozen_reference,
    mean_energy,
    pair_batch,
    support_weight,
    train_dpo,
    train_sft,
)
from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer
from bicpo_wbc.train.requests import CandidateError, RequestBuffer, record_requests
from controllers.ik import ChunkIK
from controllers.task_space import task_space_chunk
from policies.base import ChunkPolicy, EnergyWeightError, PolicyBatch, waypoint_mean
from policies.rtc import RTCConfig, RTCSampler

TINY = ModelSize(d_model=32, heads=2, layers=1)


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def panda_tokenizer():
    return robots.load_robot("panda"), suite_tokenizer("panda")


def tiny_policy(kind: str, panda_tokenizer, seed: int = 0) -> ChunkPolicy:
    robot, tokenizer = panda_tokenizer
    torch.manual_seed(seed)
    layout = PairLayout(alignment="handoff" if kind == "bicpo" else "request")
    policy = make_policy(kind, robot, layout, tokenizer, TINY)
    return RTCSampler(policy, RTCConfig()) if kind == "rtc" else policy


def random_requests(vocab_size: int, R: int = 6, n: int = 8, d_a: int = 10, seed: int = 0) -> RequestBuffer:
    """Requests with random inputs of the Panda's shapes (T = 4, H = 16, L = 16)."""
    rng = np.random.default_rng(seed)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    return RequestBuffer(
        instruction=rng.integers(0, vocab_size, (R, 16)), instruction_mask=np.ones((R, 16), bool),
        visual=f32(R, 4, 8, 24), visual_mask=rng.random((R, 4, 8)) > 0.3, proprio=f32(R, 4, 2 * n),
        executed=f32(R, 4, n), history_mask=np.ones((R, 4), bool), handoff=f32(R, 6 * n), prefix=f32(R, 16, d_a),
        delay=rng.integers(3, 6, R), outgoing=np.zeros((R, 2, n)), handoff_q=np.zeros((R, n)),
        cycle=np.arange(R), episode=np.zeros(R, np.int64), alignment="request", action_space="task",
    )  # fmt: skip


def random_pairs(requests: RequestBuffer, P: int = 8, q: float | None = None, seed: int = 0) -> PreferencePairs:
    rng = np.random.default_rng(seed)
    H, d_a = requests.prefix.shape[1:]
    chunks = lambda: rng.normal(scale=0.7, size=(P, H, d_a)).astype(np.float32)  # noqa: E731
    confidence = rng.uniform(0.2, 1.0, P) if q is None else np.full(P, q)
    cost = rng.uniform(0.0, 1e-3, P)
    return PreferencePairs(
        request=np.arange(P) % len(requests), preferred_seed=np.arange(P), rejected_seed=np.arange(P) + P,
        preferred=chunks(), rejected=chunks(), preferred_cost=cost, rejected_cost=cost + 1e-3,
        confidence=confidence, preferred_energy=np.ones(P), rejected_energy=np.ones(P), meta={},
    )  # fmt: skip


def replay_pairs(requests: RequestBuffer, seed: int = 1) -> Pairs:
    """Demonstration pairs of the requests' shapes: two episodes of 40 random frames, a pair
    at every other cycle."""
    rng = np.random.default_rng(seed)
    _, T, N, d_v = requests.visual.shape
    H, d_a = requests.prefix.shape[1:]
    F, n, d_p = 80, requests.executed.shape[-1], requests.proprio.shape[-1]
    f32 = lambda *shape: rng.normal(scale=0.7, size=shape).astype(np.float32)  # noqa: E731
    frames = Frames(
        visual=f32(F, N, d_v), present=rng.random((F, N)) > 0.3, proprio=f32(F, d_p), executed=f32(F, n),
        actions=f32(F, d_a), instruction=requests.instruction[:2], instruction_mask=requests.instruction_mask[:2],
        start=np.array([0, 40]), length=np.array([40, 40]),
    )  # fmt: skip
    request = np.tile(np.arange(0, 36, 2), 2)
    P = len(request)
    layout = dataclasses.replace(PairLayout(), history=T, horizon=H)
    return Pairs(frames=frames, layout=layout, episode=np.repeat([0, 1], P // 2), request=request,
                 delay=np.full(P, 4), handoff=f32(P, 6 * n), referents=np.full((P, 2), -1))  # fmt: skip


class QuadraticPolicy(ChunkPolicy):
    """A stub with a known energy: E = mean((chunk - w + tau eps)^2) over the elements (waypoints
    weighted as `waypoint_mean` weights them); loss = sum(w^2)."""

    def __init__(self, w: torch.Tensor):
        super().__init__()
        self.w = nn.Parameter(w.clone())

    def condition(self, batch):
        return None

    def sample(self, condition, *, noise=None, generator=None):
        raise NotImplementedError

    def energy(self, condition, chunk, tau, noise, weights=None):
        return waypoint_mean(chunk - self.w + tau[:, None, None] * noise, weights)

    def loss(self, batch, *, generator=None):
        return self.w.pow(2).sum()

    def sampling_times(self):
        return (1.0,)


def test_the_loss_equals_a_hand_computed_value():
    g = torch.Generator().manual_seed(0)
    P, H, d_a, D = 3, 4, 2, 2
    policy, reference = QuadraticPolicy(torch.randn(d_a, generator=g)), QuadraticPolicy(torch.randn(d_a, generator=g))
    plus, minus = torch.randn(P, H, d_a, generator=g), torch.randn(P, H, d_a, generator=g)
    q = torch.tensor([1.0, 0.5, 0.25])
    draws = EnergyDraws(tau=torch.rand(D, P, generator=g), noise=torch.randn(D, P, H, d_a, generator=g))
    config = DPOConfig(beta=3.0, lambda_plus=0.4, lambda_replay=0.7)
    batch = PairBatch(requests=None, preferred=plus, rejected=minus, confidence=q)  # the stub ignores requests
    replay = PolicyBatch(*[torch.zeros(1, 1)] * 7)  # its loss ignores the batch too
    terms = dpo_terms(policy, reference, batch, draws, config, replay=replay)

    def energy(w, chunk):  # float64, by hand: mean over draws of the per-element mean
        w, chunk = w.detach().double().numpy(), chunk.double().numpy()
        tau, eps = draws.tau.double().numpy(), draws.noise.double().numpy()
        per_draw = [((chunk - w + tau[d][:, None, None] * eps[d]) ** 2).mean(axis=(1, 2)) for d in range(D)]
        return np.mean(per_draw, axis=0)

    w, w_ref = policy.w, reference.w
    delta = (energy(w, minus) - energy(w, plus)) - (energy(w_ref, minus) - energy(w_ref, plus))
    preference = np.mean(-q.double().numpy() * np.log(1.0 / (1.0 + np.exp(-3.0 * delta))))
    expected = preference + 0.4 * energy(policy.w, plus).mean() + 0.7 * float((policy.w.detach().double() ** 2).sum())
    np.testing.assert_allclose(terms.delta.double().numpy(), delta, rtol=1e-5)
    np.testing.assert_allclose(terms.preference.item(), preference, rtol=1e-5)
    np.testing.assert_allclose(terms.total.item(), expected, rtol=1e-5)
    terms.total.backward()
    assert policy.w.grad is not None and reference.w.grad is None


@pytest.mark.parametrize("kind", ["bicpo", "rtc"])
def test_at_the_first_step_the_policy_is_its_reference(kind, panda_tokenizer):
    policy = tiny_policy(kind, panda_tokenizer)
    requests = random_requests(panda_tokenizer[1].vocab_size)
    pairs = random_pairs(requests, q=0.7)
    seen = []
    config = DPOConfig(steps=2, batch_size=4, lr=1e-3, lambda_plus=0.0, lambda_replay=0.0, progress=False)
    train_dpo(policy, pairs, requests, None, config, on_step=lambda step, terms: seen.append(terms))
    first = seen[0]
    assert torch.equal(first.delta, torch.zeros_like(first.delta))  # exactly: the same computation
    assert first.preference.item() == pytest.approx(0.7 * math.log(2.0), rel=1e-6)
    assert first.total.item() == pytest.approx(0.7 * math.log(2.0), rel=1e-6)
    assert not torch.equal(seen[1].delta, torch.zeros_like(seen[1].delta))  # the update moved it


def _snapshot(policy):
    return {name: tensor.detach().clone() for name, tensor in policy.state_dict().items()}


def _changed(before, policy):
    return {name for name, tensor in policy.state_dict().items() if not torch.equal(before[name], tensor)}


def _run(policy, panda_tokenizer, steps=3):
    requests = random_requests(panda_tokenizer[1].vocab_size)
    config = DPOConfig(steps=steps, batch_size=4, lr=1e-2, progress=False)
    return train_dpo(policy, random_pairs(requests), requests, replay_pairs(requests), config)


def test_bicpo_dpo_updates_only_the_continuation_parameters(panda_tokenizer):
    policy = tiny_policy("bicpo", panda_tokenizer)
    names = {id(p): name for name, p in policy.named_parameters()}
    continuation = {names[id(p)] for p in policy.continuation_parameters()}
    semantic = {names[id(p)] for p in policy.semantic_parameters()}
    before = _snapshot(policy)
    _run(policy, panda_tokenizer)
    changed = _changed(before, policy)
    assert changed <= continuation and not changed & semantic
    for prefix in ("handoff.", "generator.W_g.", "generator.expert.head.", "generator.expert.blocks.0.mlp."):
        assert any(name.startswith(prefix) for name in changed), prefix
    for name in semantic:  # the semantic pathway bit-identical
        assert torch.equal(before[name], policy.state_dict()[name])
    assert all(p.requires_grad for p in policy.parameters())  # the flags are restored


def test_bicpo_dpo_of_the_handoff_scope_updates_only_p_psi_and_w_g(panda_tokenizer):
    policy = tiny_policy("bicpo", panda_tokenizer)
    names = {id(p): name for name, p in policy.named_parameters()}
    pathway = {names[id(p)] for p in policy.handoff_parameters()}
    before = _snapshot(policy)
    requests = random_requests(panda_tokenizer[1].vocab_size)
    config = DPOConfig(steps=3, batch_size=4, lr=1e-2, progress=False, trains="handoff")
    train_dpo(policy, random_pairs(requests), requests, replay_pairs(requests), config)
    changed = _changed(before, policy)
    assert changed and changed <= pathway and any(name.startswith("generator.W_g.") for name in changed)
    with pytest.raises(DPOError, match="one DPO scope"):
        host = tiny_policy("flow-matching", panda_tokenizer)
        train_dpo(host, random_pairs(requests), requests, replay_pairs(requests), config)
    with pytest.raises(DPOError, match="trains = 'all'"):
        DPOConfig(trains="all")


@pytest.mark.parametrize("kind", ["flow-matching", "rtc", "legato"])
def test_host_dpo_updates_only_the_velocity_network(kind, panda_tokenizer):
    policy = tiny_policy(kind, panda_tokenizer)
    before = _snapshot(policy)
    _run(policy, panda_tokenizer)
    changed = _changed(before, policy)
    network = "host.network." if kind == "rtc" else "network."
    assert changed and all(name.startswith(network) for name in changed)
    assert any(name.startswith(network + "blocks.0.cross_attention") for name in changed)


def test_dpo_refuses_what_it_cannot_train(panda_tokenizer):
    requests = random_requests(panda_tokenizer[1].vocab_size)
    pairs = random_pairs(requests)
    with pytest.raises(DPOError, match="no DPO parameter scope for a QuadraticPolicy"):
        train_dpo(QuadraticPolicy(torch.zeros(10)), pairs, requests, None, DPOConfig(lambda_replay=0.0, progress=False))
    with pytest.raises(DPOError, match="lambda_replay = 1.0 needs replay_pairs"):
        train_dpo(tiny_policy("flow-matching", panda_tokenizer), pairs, requests, None, DPOConfig(progress=False))
    with pytest.raises(DPOError, match="the preference pair set is empty"):
        train_dpo(tiny_policy("flow-matching", panda_tokenizer), random_pairs(requests, P=0), requests, None,
                  DPOConfig(lambda_replay=0.0, progress=False))  # fmt: skip
    with pytest.raises(DPOError, match="beta = 0"):
        DPOConfig(beta=0)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["bicpo", "flow-matching"])
def test_a_short_dpo_run_raises_the_preferred_relative_likelihood(kind, panda_tokenizer):
    policy = tiny_policy(kind, panda_tokenizer)
    reference = frozen_reference(policy)
    requests = random_requests(panda_tokenizer[1].vocab_size)
    pairs = random_pairs(requests, P=8)
    assert np.all(evaluate_delta(policy, reference, pairs, requests) == 0)
    # far-apart random pairs: a light support term, so that the preference shows in 40 steps
    config = DPOConfig(steps=40, batch_size=8, lr=2e-3, lambda_plus=1.0, progress=False)
    train_dpo(policy, pairs, requests, replay_pairs(requests), config)
    delta = evaluate_delta(policy, reference, pairs, requests, seed=5)
    assert np.all(delta > 0), delta


def _preferred_energy(policy, pairs, requests):
    batch = pair_batch(pairs, requests, np.arange(len(pairs)))
    draws = draw_energy_samples(16, batch.preferred, torch.Generator().manual_seed(9), policy.sampling_times())
    with torch.no_grad():
        return mean_energy(policy, policy.condition(batch.requests), batch.preferred, draws).mean().item()


def test_sft_changes_the_policy_and_lowers_the_preferred_energy(panda_tokenizer):
    policy = tiny_policy("bicpo", panda_tokenizer)
    requests = random_requests(panda_tokenizer[1].vocab_size)
    pairs = random_pairs(requests, P=8)
    before, energy = _snapshot(policy), _preferred_energy(policy, pairs, requests)
    config = DPOConfig(steps=25, batch_size=8, lr=2e-3, lambda_replay=0.0, progress=False)
    train_sft(policy, pairs, requests, None, config)
    assert _changed(before, policy)
    assert _preferred_energy(policy, pairs, requests) < 0.9 * energy


def test_recorded_requests_pairs_dpo_and_a_bundle_fit_together(panda_tokenizer, tmp_path):
    robot, tokenizer = panda_tokenizer
    policy = tiny_policy("bicpo", panda_tokenizer)
    n, home = robot.spec.n, task_space_chunk(robot, robot.spec.home[None])[0]
    std = np.r_[[0.005] * 3, [0.01] * 6, [0.001]]  # mm-scale chunks around home: reachable
    normalizer = Normalizer(home, std, np.zeros(2 * n), np.ones(2 * n), robot.spec.home, np.ones(n))
    layout = PairLayout()
    bundle = Bundle(robot="panda", kind="bicpo", policy=policy, tokenizer=tokenizer, normalizer=normalizer,
                    layout=layout, handoff_active=True)  # fmt: skip
    requests = record_requests(bundle, episodes=1, max_seconds=2 * layout.stride * robot.spec.control_period, seed=0)
    pairs = build_preference_pairs(policy, requests, ChunkIK(robot), normalizer, CandidateConfig(margin=1e-6))
    assert len(pairs) > 0
    config = DPOConfig(steps=2, batch_size=4, progress=False)
    train_dpo(policy, pairs, requests, replay_pairs(requests), config)
    path = save_bundle(tmp_path / "dpo", robot="panda", kind="bicpo", policy=policy, tokenizer=tokenizer,
                       normalizer=normalizer, layout=layout)  # fmt: skip
    loaded = load_bundle(path, robot="panda", kind="bicpo")
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), loaded.policy.state_dict().values()))


def test_energy_draws_cover_the_flow_times_asked_for_evenly():
    like = torch.zeros(5, 16, 10)
    draws = draw_energy_samples(4, like, torch.Generator().manual_seed(0), (1.0, 0.5))
    assert draws.tau.shape == (4, 5) and draws.noise.shape == (4, 5, 16, 10)
    for row in draws.tau.T.tolist():  # each row: both times, twice each
        assert sorted(row) == [0.5, 0.5, 1.0, 1.0]
    ten = draw_energy_samples(3, like, torch.Generator().manual_seed(1), tuple(1.0 - i / 10 for i in range(10)))
    assert {round(t, 6) for t in ten.tau.flatten().tolist()} <= {round(1.0 - i / 10, 6) for i in range(10)}
    assert all(len(set(row)) == 3 for row in ten.tau.T.tolist())  # three different times per row
    with pytest.raises(DPOError, match="taus"):
        DPOConfig(taus=(0.5, 1.2))
    with pytest.raises(DPOError, match="taus"):
        DPOConfig(taus=())


@pytest.mark.parametrize("kind", ["bicpo", "flow-matching", "rtc", "legato"])
def test_each_policy_names_the_flow_times_its_sampler_visits(kind, panda_tokenizer):
    policy = tiny_policy(kind, panda_tokenizer)
    seen = []  # the flow times the networks are read at, in order
    if kind == "bicpo":
        prepare = policy.generator.expert.prepare
        policy.generator.expert.prepare = lambda tau, *args: seen.append(tau[0].item()) or prepare(tau, *args)
    else:
        network = policy.host.network if kind == "rtc" else policy.network
        network.register_forward_pre_hook(lambda module, args: seen.append(args[1][0].item()))
    requests = random_requests(panda_tokenizer[1].vocab_size, R=2)
    policy.sample(policy.condition(requests.batch(np.arange(2))), generator=torch.Generator().manual_seed(0))
    visited = [t for i, t in enumerate(seen) if i == 0 or t != seen[i - 1]]
    assert list(policy.sampling_times()) == pytest.approx(visited) and policy.sampling_times()[0] == 1.0


def test_dpo_refuses_pairs_whose_energies_were_scored_at_other_times(panda_tokenizer):
    policy = tiny_policy("bicpo", panda_tokenizer)
    requests = random_requests(panda_tokenizer[1].vocab_size)
    pairs = random_pairs(requests)
    pairs = dataclasses.replace(pairs, meta={"energy_taus": [1.0]})  # a beta from tau = 1 energies alone
    assert policy.sampling_times() == (1.0, 0.5)
    with pytest.raises(DPOError, match="scored at tau"):
        train_dpo(policy, pairs, requests, None, DPOConfig(steps=1, lambda_replay=0.0, progress=False))
    train_dpo(policy, pairs, requests, None, DPOConfig(steps=1, taus=(1.0,), lambda_replay=0.0, progress=False))


def test_the_default_support_weight_is_the_preference_pull_on_the_preferred_energy(panda_tokenizer):
    policy = tiny_policy("bicpo", panda_tokenizer)
    requests = random_requests(panda_tokenizer[1].vocab_size)
    pairs = random_pairs(requests, P=8)
    terms = []
    config = DPOConfig(steps=1, beta=7.0, lambda_replay=0.0, progress=False)
    train_dpo(policy, pairs, requests, None, config, on_step=lambda step, t: terms.append(t))
    (t,) = terms
    weight = (t.total - t.preference).item() / t.preferred_energy.item()
    assert weight == pytest.approx(np.mean(pairs.confidence) * 7.0 / 2, rel=1e-5)
    assert support_weight(pairs.confidence, 7.0) == pytest.approx(np.mean(pairs.confidence) * 3.5)


def test_the_handoff_window_weights_the_entries_from_the_handoff_on(panda_tokenizer):
    requests = random_requests(panda_tokenizer[1].vocab_size)  # request-aligned: the handoff is entry k
    weights = requests.handoff_weights(np.arange(len(requests)), 2).numpy()
    for row, k in zip(weights, requests.delay):
        assert row.sum() == 2 and row[k] == row[k + 1] == 1
    aligned = dataclasses.replace(requests, alignment="handoff")
    np.testing.assert_array_equal(aligned.handoff_weights(np.arange(3), 2).numpy()[:, :3], [[1, 1, 0]] * 3)
    assert requests.handoff_weights(np.arange(3), None) is None
    with pytest.raises(CandidateError, match="does not fit"):
        requests.handoff_weights(np.arange(3), 16)


@pytest.mark.parametrize("kind", ["bicpo", "flow-matching", "rtc", "legato", "training-rtc"])
def test_equal_waypoint_weights_give_the_plain_energy_and_a_window_moves_it(kind, panda_tokenizer):
    policy = tiny_policy(kind, panda_tokenizer)
    requests = random_requests(panda_tokenizer[1].vocab_size, R=4)
    g = torch.Generator().manual_seed(3)
    chunk, noise = torch.randn(4, 16, 10, generator=g), torch.randn(4, 16, 10, generator=g)
    tau = torch.full((4,), 0.5)
    with torch.no_grad():
        condition = policy.condition(requests.batch(np.arange(4)))
        plain = policy.energy(condition, chunk, tau, noise)
        equal = policy.energy(condition, chunk, tau, noise, torch.full((4, 16), 0.3))
        window = policy.energy(condition, chunk, tau, noise, requests.handoff_weights(np.arange(4), 2))
    np.testing.assert_allclose(equal.numpy(), plain.numpy(), rtol=1e-5)
    assert not np.allclose(window.numpy(), plain.numpy(), rtol=1e-3)
    with pytest.raises(EnergyWeightError):
        policy.energy(condition, chunk, tau, noise, torch.zeros(4, 16))


def test_the_windowed_loss_equals_a_hand_computed_value():
    g = torch.Generator().manual_seed(1)
    P, H, d_a = 3, 4, 2
    policy, reference = QuadraticPolicy(torch.randn(d_a, generator=g)), QuadraticPolicy(torch.randn(d_a, generator=g))
    plus, minus = torch.randn(P, H, d_a, generator=g), torch.randn(P, H, d_a, generator=g)
    window = torch.tensor([[1.0, 1.0, 0.0, 0.0], [0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    draws = EnergyDraws(tau=torch.rand(1, P, generator=g), noise=torch.randn(1, P, H, d_a, generator=g))
    batch = PairBatch(requests=None, preferred=plus, rejected=minus, confidence=torch.ones(P), weights=window)
    terms = dpo_terms(policy, reference, batch, draws, DPOConfig(beta=2.0, lambda_plus=0.0, lambda_replay=0.0))

    def energy(w, chunk):  # by hand: the mean over the two windowed entries of each row
        e = ((chunk - w.detach() + draws.tau[0][:, None, None] * draws.noise[0]) ** 2).mean(dim=2).double()
        return torch.stack([e[p][window[p] > 0].mean() for p in range(P)]).numpy()

    delta = (energy(policy.w, minus) - energy(policy.w, plus)) - (energy(reference.w, minus) - energy(reference.w, plus))
    np.testing.assert_allclose(terms.delta.double().numpy(), delta, rtol=1e-5)


def test_dpo_refuses_pairs_whose_energies_were_scored_on_another_window(panda_tokenizer):
    policy = tiny_policy("bicpo", panda_tokenizer)
    requests = dataclasses.replace(random_requests(panda_tokenizer[1].vocab_size), alignment="handoff")
    pairs = random_pairs(requests)  # meta without "energy_window": scored on the whole chunk
    config = DPOConfig(steps=1, lambda_replay=0.0, progress=False, handoff_window=2)
    with pytest.raises(DPOError, match="handoff window"):
        train_dpo(policy, pairs, requests, None, config)
    windowed = dataclasses.replace(pairs, meta={"energy_window": 2})
    with pytest.raises(DPOError, match="handoff window"):
        train_dpo(policy, windowed, requests, None, dataclasses.replace(config, handoff_window=None))
    reference = frozen_reference(policy)
    train_dpo(policy, windowed, requests, None, dataclasses.replace(config, steps=3, lr=1e-3))
    assert not np.allclose(evaluate_delta(policy, reference, windowed, requests, draws=2, window=2), 0.0)
