"""Best-of-N selection: with one candidate it is the plain source, with more the executed chunk is
the valid candidate of lowest J_cont (the executor's own handoff record says so), and invalid
candidates are never chosen."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import robots
from bicpo_wbc import runtime
from bicpo_wbc.runtime.rollout import HandoffRollout
from bicpo_wbc.runtime.selection import BestOfSource, SelectionError, repeat_batch, select_candidate
from controllers.ik import ChunkIK
from controllers.servo import MujocoServo

BUNDLES = Path(__file__).resolve().parent.parent / "bicpo_wbc" / "checkpoints" / "panda"

pytestmark = pytest.mark.usefixtures("one_thread")


def _token(position, size, color, category):
    """An object token in the lab's layout: [position 3 | rotation 6D 6 | size 3 | color 7 | category 5]."""
    row = np.zeros(24)
    row[0:3], row[3:9], row[9:12] = position, [1, 0, 0, 0, 1, 0], size
    row[12 + color], row[19 + category] = 1.0, 1.0
    return row


class Recording:
    """A chunk source that passes requests to another and keeps what it returned (and, for a
    BestOfSource, its Selection)."""

    def __init__(self, source):
        self.source, self.alignment = source, source.alignment
        self.chunks, self.selections = [], []

    def __call__(self, request):
        chunk = self.source(request)
        self.chunks.append(chunk)
        self.selections.append(getattr(self.source, "last", None))
        return chunk


def _drive(folder: str, cycles: int, candidates: int | None, seed: int = 0):
    """Run a shipped Panda bundle for `cycles` on the bare servo (no scene; a red block and a
    blue pad as constant object tokens), plain (`candidates` None) or best-of-N; the executor's
    log and the recorded source."""
    robot = robots.load_robot("panda")
    bundle = runtime.load_bundle(BUNDLES / folder, robot="panda")
    arm = MujocoServo(robot)
    arm.reset(robot.spec.home)
    tokens, mask = np.zeros((8, 24)), np.zeros(8, dtype=bool)
    tokens[0] = _token([0.5, 0.1, 0.02], [0.04, 0.04, 0.04], color=0, category=0)
    tokens[1] = _token([0.45, -0.2, 0.001], [0.08, 0.08, 0.002], color=2, category=1)
    mask[:2] = True
    observe = lambda: runtime.Observation(arm.measured_q(), arm.measured_v(), tokens, mask)  # noqa: E731
    ik = ChunkIK(robot, runtime.policy_ik_config("panda"))
    instruction = "place the red block on the blue pad"
    if candidates is None:
        source = runtime.bundle_source(bundle, observe, robot, instruction, seed=seed)
    else:
        source = runtime.bundle_source(bundle, observe, robot, instruction, seed=seed, source_class=BestOfSource,
                                       ik=ik, candidates=candidates)  # fmt: skip
    recorded = Recording(source)
    mapper = ik.mapper(bundle.layout.action_space, accept_infeasible=True)
    log = runtime.AsyncExecutor(arm, recorded, mapper, runtime.RandomDelay((3, 4, 5), np.random.default_rng(seed)),
                                bundle.layout.stride).run(cycles)  # fmt: skip
    return log, recorded


@pytest.mark.parametrize("folder", ["bicpo", "flow-matching", "rtc", "legato"])
def test_one_candidate_is_the_plain_source_chunk_for_chunk(folder):
    plain_log, plain = _drive(folder, 24, None)
    best_log, best = _drive(folder, 24, 1)
    assert len(plain.chunks) == len(best.chunks) == 3
    for a, b in zip(plain.chunks, best.chunks):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.array(plain_log.commands), np.array(best_log.commands))
    assert [s.chosen for s in best.selections] == [0, 0, 0]


@pytest.mark.parametrize(("folder", "candidates"), [("bicpo", 4), ("flow-matching", 8)])
def test_the_executed_chunk_is_the_valid_candidate_of_lowest_j_cont(folder, candidates):
    log, best = _drive(folder, 40, candidates)
    assert len(best.selections) == 5 and log.handoff_count == 5
    spread = False
    for selection, record in zip(best.selections, log.handoffs):
        costs, valid = selection.costs, selection.valid
        assert costs.shape == valid.shape == (candidates,)
        assert valid.any() and np.isinf(costs[~valid]).all()
        assert valid[selection.chosen] and (costs[selection.chosen] <= costs[valid]).all()
        # what the executor then executed and recorded is the chosen candidate's a_0
        assert record.jump + record.trend == pytest.approx(costs[selection.chosen], rel=1e-9, abs=1e-15)
        spread |= bool(np.ptp(costs[valid]) > 0)
    assert spread  # the candidates differ, so choosing among them is not trivial


def _request(robot, k=4):
    """A request at rest at home: k outgoing commands holding home."""
    arm = MujocoServo(robot)
    arm.reset(robot.spec.home)
    outgoing = np.repeat(arm.state.command[None], k, axis=0)
    handoff = HandoffRollout(robot).roll(arm.state, outgoing)
    return runtime.ChunkRequest(0, k, arm.state, outgoing, handoff, np.zeros((0, robot.spec.n)), outgoing)


def test_invalid_candidates_are_never_chosen_and_none_valid_falls_back_to_the_first(panda):
    ik = ChunkIK(panda, runtime.policy_ik_config("panda"))
    request = _request(panda)
    home, H = panda.spec.home, 8
    step = np.zeros(panda.spec.n)
    step[:7] = 0.002  # arm joints only, the gripper stays at its limit
    moving = np.array([home + step * (j + 1) for j in range(H)])  # a valid chunk, a_0 off by one step
    still = np.repeat(home[None], H, axis=0)  # a_0 exactly the last command: J_cont 0
    nan = still.copy()
    nan[5, 2] = np.nan
    far = still.copy()
    far[4, :7] += 1.0  # beyond v_max T from its neighbours: an infeasible waypoint
    selection = select_candidate(np.stack([nan, moving, far, moving * 1.0]), request, ik, "joint", 0)
    assert selection.valid.tolist() == [False, True, False, True]
    assert selection.chosen == 1 and np.isinf(selection.costs[[0, 2]]).all() and selection.costs[1] > 0
    assert select_candidate(np.stack([far, still]), request, ik, "joint", 0).chosen == 1
    none = select_candidate(np.stack([far, nan]), request, ik, "joint", 0)
    assert none.chosen == 0 and not none.valid.any()
    # the first `skip` entries execute before the handoff: a NaN there is never mapped
    assert select_candidate(np.stack([nan]), request, ik, "joint", 6).valid.tolist() == [True]


def test_an_unsafe_handoff_state_leaves_no_valid_candidate(panda):
    request = _request(panda)
    outside = request.handoff.handoff.q.copy()
    outside[0] = panda.spec.position_max[0] + 0.5
    # the setpoint and the last command both outside the limits: whichever the IK maps from
    state = dataclasses.replace(request.handoff.handoff, q=outside, command=outside)
    handoff = dataclasses.replace(request.handoff, handoff=state)
    unsafe = dataclasses.replace(request, handoff=handoff)
    ik = ChunkIK(panda, runtime.policy_ik_config("panda"))
    still = np.repeat(panda.spec.home[None], 8, axis=0)
    selection = select_candidate(still[None], unsafe, ik, "joint", 0)
    assert selection.chosen == 0 and not selection.valid.any()


def test_bad_arguments_are_refused(panda, aloha):
    ik = ChunkIK(panda, runtime.policy_ik_config("panda"))
    with pytest.raises(SelectionError, match=r"candidates of shape \(8, 7\)"):
        select_candidate(np.zeros((8, 7)), _request(panda), ik, "joint", 0)
    with pytest.raises(SelectionError, match="H > 8"):
        select_candidate(np.zeros((1, 8, 8)), _request(panda), ik, "joint", 8)
    bundle = runtime.load_bundle(BUNDLES / "flow-matching", robot="panda")
    arm = MujocoServo(panda)
    observe = lambda: runtime.Observation(arm.measured_q(), arm.measured_v(), np.zeros((8, 24)), np.zeros(8, bool))  # noqa: E731
    with pytest.raises(SelectionError, match="candidates = 0"):
        runtime.bundle_source(bundle, observe, panda, "x", source_class=BestOfSource, ik=ik, candidates=0)
    with pytest.raises(SelectionError, match="an IK for the 'aloha'"):
        runtime.bundle_source(bundle, observe, panda, "x", source_class=BestOfSource,
                              ik=ChunkIK(aloha, runtime.policy_ik_config("aloha")), candidates=2)  # fmt: skip


def test_a_repeated_batch_holds_each_request_n_times_in_a_row():
    import torch

    from policies.base import PolicyBatch

    two = PolicyBatch(*(torch.arange(2)[:, None] + torch.zeros(2, 3) for _ in range(7)))
    four = repeat_batch(two, 2)
    assert four.batch_size == 4 and four.handoff is None and four.target is None
    assert four.visual[:, 0].tolist() == [0, 0, 1, 1]


@pytest.mark.parametrize("best_of", [1, 4])
def test_an_evaluated_row_selects_with_the_scenes_ik_when_it_samples_several(monkeypatch, best_of):
    from types import SimpleNamespace

    import bicpo_wbc.evaluate as evaluate
    from bicpo_wbc.runtime.source import POLICY_POSITION_TOLERANCE

    seen = []

    def fake_episode(scene, task, factory, *args, **kwargs):
        seen.append((factory(scene, task, None), scene))
        log = SimpleNamespace(events=[], handoffs=[], commands=[])
        return SimpleNamespace(success=(True,), depth=1, jump=0.0, trend=0.0, log=log)

    monkeypatch.setattr(evaluate, "run_episode", fake_episode)
    method = evaluate.Method("fm", BUNDLES / "flow-matching", best_of=best_of)
    evaluate.evaluate_method(method, "panda", episodes=1, progress=False)
    (source, scene), = seen
    if best_of == 1:
        assert type(source) is runtime.PolicySource
    else:
        assert isinstance(source, BestOfSource) and source.candidates == best_of
        assert source.ik.table == scene.table and source.ik.config.position_tolerance == POLICY_POSITION_TOLERANCE


def test_a_row_samples_at_least_one_candidate_and_the_expert_exactly_one(tmp_path):
    from bicpo_wbc.evaluate import EvaluationError, Method

    with pytest.raises(EvaluationError, match="best_of = 0, expected at least 1"):
        Method("m", tmp_path, best_of=0)
    with pytest.raises(EvaluationError, match="best_of = 4, expected 1 for the scripted expert"):
        Method("m", None, kind="expert", best_of=4)


def test_the_evaluation_command_line_makes_a_row_per_bundle_and_candidate_count(monkeypatch, capsys, tmp_path):
    import bicpo_wbc.evaluate as evaluate

    with pytest.raises(SystemExit) as exit_:
        evaluate.main(["--bundle", "b", "--best-of", "4,0"])
    assert exit_.value.code == 2 and "--best-of: '4,0': expected comma-separated integers >= 1" in capsys.readouterr().err
    seen = []
    monkeypatch.setattr(evaluate, "evaluate_settings", lambda settings, robot, **kwargs: seen.append((settings, kwargs)) or [])
    monkeypatch.setattr(evaluate, "single_threaded", lambda: None)
    evaluate.main(["--bundle", str(tmp_path / "fm"), "--bundle", str(tmp_path / "b"), "--best-of", "1,8",
                   "--merge", "blend", "--delay", "4", "--expert", "--episodes", "3"])  # fmt: skip
    (settings, kwargs), = seen
    assert [(s.method.name, s.method.best_of, s.method.merge, s.delay) for s in settings] == [
        ("fm, blend", 1, "blend", "4"), ("fm, blend, best-of-8", 8, "blend", "4"),
        ("b, blend", 1, "blend", "4"), ("b, blend, best-of-8", 8, "blend", "4"),
        (evaluate.EXPERT_ROW, 1, "replace", "4"),
    ]  # fmt: skip
    assert kwargs["seed"] == evaluate.SEED_SETS["dev"] and kwargs["episodes"] == 3
