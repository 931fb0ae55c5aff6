"""Scripted experts and episodes: fixed-seed successes through the executor, recordings, chains."""

import numpy as np
import pytest

from bicpo_wbc import sim
from bicpo_wbc.data import Episode
from bicpo_wbc.episodes import (
    EpisodeError,
    expert_episode,
    expert_factory,
    make_expert_episode,
    run_episode,
    sample_task_of_kind,
)
from bicpo_wbc.runtime.executor import FixedDelay
from bicpo_wbc.runtime.rollout import HandoffRollout
from bicpo_wbc.sim.experts import ExpertConfig, ExpertError, make_expert
from bicpo_wbc.sim.experts import aloha as aloha_experts
from controllers.ik import ChunkIK, IKConfig
from controllers.task_space import task_space_chunk
from controllers.timing import ServoState


@pytest.fixture(scope="module")
def panda_scene(panda):
    return sim.panda_tabletop(robot=panda)


@pytest.fixture(scope="module")
def panda_mapper(panda):
    return ChunkIK(panda, IKConfig.for_robot(panda.spec)).mapper("task")


@pytest.mark.parametrize("kind", ["pick_up", "place_on_pad", "push"])
def test_panda_experts_succeed_through_the_executor(kind):
    result = expert_episode(0, "panda", kind, delay=4)
    assert result.tasks[0].kind == kind
    assert result.success == (True,) and result.depth == 1
    assert not [e for e in result.log.events if e.kind != "hold"], result.log.events
    # the episode stopped at success: the log ends at the cycle the predicate first held
    assert len(result.log.commands) == round(result.seconds[0] / 0.05)
    assert result.jump > 0 and np.isfinite(result.trend)


@pytest.mark.slow
def test_an_aloha_insertion_twists_over_a_near_straight_wrist_without_refusals():
    # seed 3: the right arm holds the peg upright over a socket on the far side of the table, its
    # wrist near straight, where a small turn about the vertical needs a large forearm roll
    result = expert_episode(3, "aloha", "insert", delay=4)
    assert result.success == (True,)
    assert not [e for e in result.log.events if e.kind == "invalid_chunk"]


@pytest.mark.parametrize("seed, crowded", [(0, True), (17, False)])
def test_an_aloha_relay_spot_is_clear_and_reachable_off_a_crowded_center_line(aloha, seed, crowded):
    scene = sim.aloha_tabletop(robot=aloha)
    rng = np.random.default_rng(seed)
    scene.reset(rng)
    expert = make_expert(scene, sample_task_of_kind(scene, rng, "insert"))
    xy = aloha_experts._free_spot(expert, "peg")
    radius = scene.object("peg").spec.footprint_radius
    for o in scene.objects:
        if o.spec.movable and o.spec.name != "peg":
            gap = np.linalg.norm(xy - scene.position(o.spec.name)[:2]) - o.spec.footprint_radius - radius
            assert gap >= aloha_experts.RELAY_CLEARANCE - 1e-9, (o.spec.name, gap)
    assert all(aloha_experts._reaches(expert, arm, xy) for arm in (0, 1))
    assert (0.0 < abs(xy[0]) <= aloha_experts.RELAY_OFFSET) if crowded else xy[0] == 0.0


@pytest.mark.slow
def test_an_aloha_handover_succeeds():
    result = expert_episode(1, "aloha", "handover", delay=4)
    assert result.success == (True,)
    task = result.tasks[0]
    assert task.kind == "handover" and {task.giver, task.receiver} == {"left", "right"}


def test_a_recorded_episode_has_consistent_shapes_and_replays_with_the_rollout(panda):
    episode = make_expert_episode(3, "panda", "pick_up")
    assert isinstance(episode, Episode) and episode.success
    episode.validate()
    n, t = panda.spec.n, episode.length
    assert episode.state.shape == (t, 2 * n)
    assert episode.objects.shape == (t, sim.MAX_OBJECTS * sim.TOKEN_DIM)
    assert episode.action.shape == episode.servo_q.shape == episode.servo_command.shape == (t, n)
    assert episode.task_action.shape == (t, 10)
    np.testing.assert_allclose(episode.task_action, task_space_chunk(panda, episode.action))
    # the servo state at t + 1 carries the command of cycle t
    np.testing.assert_array_equal(episode.servo_command[1:], episode.action[:-1])
    rollout, k = HandoffRollout(panda), 4
    for r in range(0, t - k, 7):
        state = ServoState(episode.servo_q[r], episode.servo_v[r], episode.servo_a[r], episode.servo_command[r])
        rolled = rollout.roll(state, episode.action[r : r + k]).handoff
        np.testing.assert_array_equal(rolled.q, episode.servo_q[r + k])
        np.testing.assert_array_equal(rolled.v, episode.servo_v[r + k])
        np.testing.assert_array_equal(rolled.a, episode.servo_a[r + k])


def test_a_chain_runs_to_its_end_without_stopping(panda_scene, panda_mapper):
    panda_scene.reset(np.random.default_rng(2))
    chain = (sim.PickUp("red"), sim.PlaceOnPad("red", "green"))
    result = run_episode(
        panda_scene, chain, expert_factory(), panda_mapper, FixedDelay(4), 8, 25.0, np.random.default_rng(2),
        record=True,
    )
    assert result.success == (True, True) and result.depth == 2
    assert [e.instruction for e in result.episodes] == [task.instruction for task in chain]
    assert sum(e.length for e in result.episodes) == len(result.log.commands)
    assert [e.kind for e in result.log.events] == ["hold"]  # only before the first chunk


class _Hold:
    """A source that keeps the arm where the handoff leaves it (it never achieves anything)."""

    alignment = "handoff"

    def __init__(self, robot):
        self.robot = robot

    def __call__(self, request):
        chunk = task_space_chunk(self.robot, request.handoff.handoff.command[None])
        return np.repeat(chunk, 16, axis=0)


def test_a_chain_stops_at_its_first_failure(panda_scene, panda_mapper):
    panda_scene.reset(np.random.default_rng(2))
    chain = (sim.PickUp("red"), sim.PlaceOnPad("red", "green"), sim.PickUp("blue"))
    experts = expert_factory()

    def factory(scene, task, rng):
        return _Hold(scene.robot) if task.kind == "place_on_pad" else experts(scene, task, rng)

    rng = np.random.default_rng(0)
    result = run_episode(panda_scene, chain, factory, panda_mapper, FixedDelay(4), 8, 10.0, rng)
    assert result.success == (True, False, False) and result.depth == 1
    assert len(result.seconds) == 2 and result.seconds[1] == pytest.approx(10.0)
    assert len(result.log.commands) == round(sum(result.seconds) / 0.05)


def test_an_already_held_block_is_not_picked_again(panda_scene, panda_mapper):
    panda_scene.reset(np.random.default_rng(4))
    rng = np.random.default_rng(4)
    pick = run_episode(panda_scene, sim.PickUp("green"), expert_factory(), panda_mapper, FixedDelay(4), 8, 25.0, rng)
    assert pick.success == (True,)
    expert = make_expert(panda_scene, sim.PlaceOnPad("green", "blue"))
    assert expert._first_stage() == [s.name for s in expert.stages].index("transport")


@pytest.mark.parametrize(
    "task, seconds, resumes, until",
    [
        (sim.PickUp("green"), 3.8, "descend", "lift"),  # halfway down to the grasp (cycles 64-88)
        (sim.PlaceOnPad("green", "blue"), 9.0, "lower", "release"),  # halfway down to the pad (cycles 168-200)
    ],
)
def test_an_expert_taking_over_above_its_goal_goes_on_down(panda_scene, panda_mapper, task, seconds, resumes, until):
    panda_scene.reset(np.random.default_rng(4))
    rng = np.random.default_rng(4)
    fresh = make_expert(panda_scene, task)
    assert fresh.stages[fresh._first_stage()].name == "approach"  # from home: the whole plan
    partial = run_episode(panda_scene, task, expert_factory(), panda_mapper, FixedDelay(4), 8, seconds, rng)
    assert partial.success == (False,)
    takeover = make_expert(panda_scene, task)
    assert takeover.stages[takeover._first_stage()].name == resumes
    start = takeover.tcp(0)[2, 3]
    heights, reached = [], []

    def before(cycle):
        reached.append(bool(reached and reached[-1]) or takeover.stages[takeover._span.index].name == until)
        if not reached[-1]:
            heights.append(takeover.tcp(0)[2, 3])

    factory = lambda *_: takeover
    rest = run_episode(panda_scene, task, factory, panda_mapper, FixedDelay(4), 8, 20.0, rng, on_cycle=before)
    assert rest.success == (True,) and reached[-1]
    # it went on down: rising to the approach (8 cm) or carrying height (10 cm) first would show here
    assert len(heights) > 10 and max(heights) < start + 0.005


def test_bad_arguments_raise_typed_errors(panda_scene, panda_mapper):
    rng = np.random.default_rng(0)
    with pytest.raises(EpisodeError, match="at least one"):
        run_episode(panda_scene, (), expert_factory(), panda_mapper, FixedDelay(4), 8, 5.0, rng)
    with pytest.raises(EpisodeError, match="max_seconds"):
        run_episode(panda_scene, sim.PickUp("red"), expert_factory(), panda_mapper, FixedDelay(4), 8, 0.0, rng)
    with pytest.raises(ExpertError, match="no expert for 'handover'"):
        make_expert(panda_scene, sim.Handover("red", "left", "right"))
    with pytest.raises(ExpertError, match="push_distance"):
        ExpertConfig(push_distance=0.05)
    panda_scene.reset(np.random.default_rng(0))
    with pytest.raises(sim.TaskError, match="no feasible 'insert'"):
        sample_task_of_kind(panda_scene, np.random.default_rng(0), "insert")
