"""Safety invariants of the IK layer for any input, checked on the returned targets with
MuJoCo's own distance computation (not through the QP), and the servo's trajectories near the
position limits.

Invariants: every target is finite and inside the position limits; every step (from the seed,
then between targets) is within v_max T; no checked pair is closer than the minimum distance;
non-finite input raises NonFiniteInputError.
"""

import mujoco
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from ruckig import InputParameter, Ruckig, Synchronization, Trajectory

from controllers.errors import TrajectoryError
from controllers.extrema import unavoidable_range
from controllers.ik import ChunkIK
from controllers.safety import (
    CollisionChecker,
    InvalidChunkError,
    InvalidSeedError,
    NonFiniteInputError,
    check_plan_within_limits,
    trajectory_position_range,
)
from controllers.task_space import task_space_chunk
from controllers.timing import POSITION_SLACK, PREFERRED_SLACK, CyclePlan, JointTiming, ServoState
from robots.errors import RobotSpecError
from robots.spec import TABLE_GEOM, TableSpec

HORIZON = 8
KINDS = ("noise", "far", "huge", "table", "cross", "collide")


@pytest.fixture(scope="module")
def iks(panda, aloha):
    return {"panda": ChunkIK(panda), "aloha": ChunkIK(aloha)}


def assert_safe(ik: ChunkIK, seed: np.ndarray, targets: np.ndarray) -> None:
    """The three invariants, verified independently on a fresh MjData of the IK's model."""
    spec = ik.spec
    assert targets.ndim == 2 and targets.shape[1] == spec.n
    assert np.isfinite(targets).all()
    assert np.all(targets >= spec.position_min) and np.all(targets <= spec.position_max)
    steps = np.abs(np.diff(np.vstack([seed, targets]), axis=0))
    assert np.all(steps <= spec.velocity_max * spec.control_period * (1 + 1e-12)), steps.max(axis=0)
    model = ik.model
    data = mujoco.MjData(model)
    joints = ik.robot.joint_indices(model)
    fromto = np.empty(6)
    for q in targets:
        data.qpos[joints.qpos] = q[joints.channel]
        mujoco.mj_kinematics(model, data)
        for g1, g2 in ik.checker.pairs:
            distance = mujoco.mj_geomDistance(model, data, g1, g2, 1.0, fromto)
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in (g1, g2)]
            assert distance >= ik.config.min_distance, (q, names, distance)


def random_seed(ik: ChunkIK, rng: np.random.Generator) -> np.ndarray:
    """A configuration that keeps every checked pair beyond the minimum distance: half of the
    time near home, otherwise anywhere in the limits (often close to the table or the other arm)."""
    spec = ik.spec
    width = spec.position_max - spec.position_min
    near_home = rng.random() < 0.5
    while True:
        if near_home:
            q = np.clip(spec.home + rng.uniform(-0.2, 0.2, spec.n) * width, spec.position_min, spec.position_max)
        else:
            q = ik.robot.random_configuration(rng)
        if ik.collision_distance(q) >= ik.config.min_distance:
            return q


def adversarial_chunk(ik: ChunkIK, seed: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """A task-space chunk (HORIZON, d_a) of one adversarial kind, built around the seed's pose."""
    chunk = task_space_chunk(ik.robot, np.tile(seed, (HORIZON, 1)))
    table = ik.table
    for arm in ik.layout.arms:
        if kind == "noise":  # anything: unnormalized rotations, random grippers and positions
            chunk[:, arm.offset : arm.offset + 10] = rng.normal(size=(HORIZON, 10)) * 2.0
        elif kind == "far":  # far outside the workspace
            chunk[:, arm.position] = rng.uniform(-1, 1, (HORIZON, 3)) * 10.0 ** rng.uniform(1, 8)
        elif kind == "huge":  # finite but huge, everywhere
            chunk[:, arm.offset : arm.offset + 10] = rng.uniform(-1, 1, (HORIZON, 10)) * 1e300
        elif kind == "table":  # inside the table, at its surface or deep below
            low = np.array(table.center) - table.half_sizes
            high = np.array(table.center) + table.half_sizes
            chunk[:, arm.position] = rng.uniform(low, high, (HORIZON, 3))
            chunk[:, arm.position.start + 2] = table.top - rng.uniform(0.0, 0.3)
    if kind == "collide":  # the poses of random configurations, many in collision
        joints = np.stack([ik.robot.random_configuration(rng) for _ in range(HORIZON)])
        chunk = task_space_chunk(ik.robot, joints)
    elif kind == "cross" and len(ik.layout.arms) == 2:  # each gripper to the other's side
        left, right = ik.layout.arms
        swapped = chunk.copy()
        swapped[:, left.position] = chunk[:, right.position] + rng.uniform(-0.1, 0.1, 3)
        swapped[:, right.position] = chunk[:, left.position] + rng.uniform(-0.1, 0.1, 3)
        chunk = swapped
    elif kind == "cross":  # one arm: straight through its own base
        chunk[:, ik.layout.arms[0].position] = rng.uniform(-0.05, 0.05, 3)
    return chunk


# ---------------------------------------------------------------------------------- properties


@settings(max_examples=120, deadline=None)
@given(name=st.sampled_from(["panda", "aloha"]), kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_task_mode_targets_are_always_safe(iks, name, kind, seed):
    ik = iks[name]
    rng = np.random.default_rng(seed)
    q0 = random_seed(ik, rng)
    chunk = adversarial_chunk(ik, q0, kind, rng)
    try:
        result = ik.solve(chunk, q0)
    except InvalidChunkError as exc:  # only a degenerate 6D rotation may refuse finite input
        assert not isinstance(exc, NonFiniteInputError) and "column" in str(exc)
        return
    assert_safe(ik, q0, result.targets)
    assert len(result.reports) == HORIZON
    assert result.valid == all(r.feasible for r in result.reports)


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(["panda", "aloha"]),
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([0.05, 1.0, 100.0, 1e300]),
)
def test_joint_mode_targets_are_always_safe(iks, name, seed, scale):
    ik = iks[name]
    rng = np.random.default_rng(seed)
    q0 = random_seed(ik, rng)
    request = q0 + rng.uniform(-1, 1, (HORIZON, ik.spec.n)) * scale
    result = ik.project(request, q0)
    assert_safe(ik, q0, result.targets)


@settings(max_examples=20, deadline=None)
@given(
    name=st.sampled_from(["panda", "aloha"]),
    mode=st.sampled_from(["task", "joint"]),
    row=st.integers(0, HORIZON - 1),
    column=st.integers(0, 100),
    value=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_non_finite_input_raises(iks, name, mode, row, column, value):
    ik = iks[name]
    seed = ik.spec.home
    if mode == "task":
        chunk = task_space_chunk(ik.robot, np.tile(seed, (HORIZON, 1)))
    else:
        chunk = np.tile(seed, (HORIZON, 1))
    chunk[row, column % chunk.shape[1]] = value
    with pytest.raises(NonFiniteInputError, match="non-finite"):
        (ik.solve if mode == "task" else ik.project)(chunk, seed)


@pytest.mark.parametrize("mode", ["task", "joint"])
@pytest.mark.parametrize(
    "bad",
    [
        lambda chunk: chunk.astype(str),  # numbers as text
        lambda chunk: [list(row) for row in chunk[:-1]] + [list(chunk[-1][:-1])],  # ragged
        lambda chunk: np.full(chunk.shape, None),  # None entries
        lambda chunk: chunk.astype(complex),  # complex numbers
        lambda chunk: chunk > 0,  # booleans
    ],
)
def test_non_numeric_input_raises_the_packages_error(iks, mode, bad):
    ik = iks["panda"]
    seed = ik.spec.home
    chunk = task_space_chunk(ik.robot, np.tile(seed, (HORIZON, 1))) if mode == "task" else np.tile(seed, (HORIZON, 1))
    method = ik.solve if mode == "task" else ik.project
    with pytest.raises(InvalidChunkError, match="not an array of real numbers"):
        method(bad(chunk), seed)
    with pytest.raises(InvalidSeedError, match="seed is not an array of real numbers"):
        method(chunk, seed.astype(str))


# ---------------------------------------------------------------------------------- targeted


def test_targets_far_outside_the_workspace(iks, robot):
    ik = iks[robot.spec.name]
    seed = robot.spec.home
    chunk = task_space_chunk(robot, np.tile(seed, (8, 1)))
    for arm in ik.layout.arms:
        chunk[:, arm.position] = (1e6, -1e6, 1e6)
    result = ik.solve(chunk, seed)
    assert_safe(ik, seed, result.targets)
    assert not result.valid and all(r.position_residual > 1e5 for r in result.reports)


def test_targets_inside_the_table(iks, robot):
    """Reaching deep into the table: the hand stops above it, the chunk is invalid."""
    ik = iks[robot.spec.name]
    seed = robot.spec.home
    chunk = task_space_chunk(robot, np.tile(seed, (60, 1)))
    for arm in ik.layout.arms:
        chunk[:, arm.position.start + 2] = ik.table.top - 0.1
    result = ik.solve(chunk, seed)
    assert_safe(ik, seed, result.targets)
    assert not result.valid
    final = result.reports[-1]
    assert ik.config.min_distance <= final.collision_distance < ik.config.min_distance + 2 * ik.config.collision_margin
    assert final.flags & final.flags.COLLISION


def test_aloha_arms_never_cross(iks, aloha):
    """Each gripper sent to the other's place: the arms meet and stop apart."""
    ik = iks["aloha"]
    seed = aloha.spec.home
    chunk = task_space_chunk(aloha, np.tile(seed, (40, 1)))
    left, right = ik.layout.arms
    chunk[:, left.position], chunk[:, right.position] = chunk[:, right.position].copy(), chunk[:, left.position].copy()
    result = ik.solve(chunk, seed)
    assert_safe(ik, seed, result.targets)
    assert not result.valid
    assert min(r.collision_distance for r in result.reports) < ik.config.min_distance + 2 * ik.config.collision_margin


def test_targets_at_the_position_limits(iks, robot):
    ik = iks[robot.spec.name]
    spec = robot.spec
    request = np.tile(spec.position_max + 5.0, (6, 1))
    result = ik.project(request, spec.home)
    assert_safe(ik, spec.home, result.targets)
    assert all(r.step_ratio <= 1.0 for r in result.reports)


# ---------------------------------------------------------------------------------- checked pairs


def _collision_geoms(model, body):
    bid = model.body(body).id
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid and model.geom_contype[g]]


def test_checked_pairs_are_the_documented_ones(iks):
    """Panda: links 2-7, hand and fingers against the table (15 pairs), and each link against every
    link two or more joints down the chain, the hand and the fingers (link7, link8 and the hand
    are one rigid body; the fingers are not checked against each other)."""
    model = iks["panda"].model
    table = model.geom(TABLE_GEOM).id
    bodies = [f"panda_link{i}" for i in range(2, 8)] + ["panda_hand", "panda_leftfinger", "panda_rightfinger"]
    on_table = {tuple(sorted((g, table))) for b in bodies for g in _collision_geoms(model, b)}
    chain = [f"panda_link{i}" for i in range(8)] + ["panda_hand"]  # the hand rides on link7
    fingers = ["panda_leftfinger", "panda_rightfinger"]
    # position along the chain: link i at i, the hand at 7 (welded to link7), the fingers at 8
    place = {name: min(i, 7) for i, name in enumerate(chain)} | {f: 8 for f in fingers}
    self_pairs = {
        tuple(sorted((g1, g2)))
        for b1 in place
        for b2 in place
        if place[b2] >= place[b1] + 2 and b1 not in fingers
        for g1 in _collision_geoms(model, b1)
        for g2 in _collision_geoms(model, b2)
    }
    assert set(iks["panda"].checker.pairs) == on_table | self_pairs
    assert len(on_table) == 15 and len(self_pairs) == 83

    model = iks["aloha"].model
    table = model.geom(TABLE_GEOM).id
    links = ["upper_arm", "upper_forearm", "lower_forearm", "wrist", "gripper_prop", "gripper_bar"]

    def arm(side, full):
        names = [f"{side}/{link}_collision" for link in (["base", "shoulder"] if full else []) + links]
        names += [f"{side}_camera", f"{side}_left_finger_coll", f"{side}_right_finger_coll"]
        return [model.geom(n).id for n in names]

    cross = {tuple(sorted((a, b))) for a in arm("left", True) for b in arm("right", True)}
    # the bases are welded to the world: mink drops base-base and base against the other shoulder
    for a, b in (("left/base", "right/base"), ("left/base", "right/shoulder"), ("left/shoulder", "right/base")):
        cross.remove(tuple(sorted((model.geom(f"{a}_collision").id, model.geom(f"{b}_collision").id))))
    on_table = {tuple(sorted((g, table))) for side in ("left", "right") for g in arm(side, False)}
    # within an arm: chain positions base 0 ... wrist 5, the gripper's geoms 6, the fingers 7
    position = dict(zip(["base", "shoulder", *links[:4]], range(6))) | {"gripper_prop": 6, "gripper_bar": 6}
    within = set()
    for side in ("left", "right"):
        place = {model.geom(f"{side}/{k}_collision").id: v for k, v in position.items()}
        place |= {model.geom(f"{side}_camera").id: 6}
        place |= {model.geom(f"{side}_{f}_finger_coll").id: 7 for f in ("left", "right")}
        within |= {tuple(sorted((a, b))) for a in place for b in place if place[b] >= place[a] + 2}
    assert set(iks["aloha"].checker.pairs) == cross | on_table | within
    assert len(cross) == 118 and len(on_table) == 18 and len(within) == 2 * 37


def test_checker_lower_bounds_never_exceed_distances(iks, robot):
    """The cheap bounds that skip pairs are lower bounds of the distance where the geoms are
    apart, and not positive where they penetrate (random configurations)."""
    ik = iks[robot.spec.name]
    checker = CollisionChecker(ik.model, ik.checker.pairs, cap=10.0)
    data = mujoco.MjData(ik.model)
    joints = robot.joint_indices(ik.model)
    rng = np.random.default_rng(5)
    fromto = np.empty(6)
    for _ in range(20):
        q = robot.random_configuration(rng)
        data.qpos[joints.qpos] = q[joints.channel]
        mujoco.mj_kinematics(ik.model, data)
        bounds = checker.lower_bounds(data)
        exact = [mujoco.mj_geomDistance(ik.model, data, g1, g2, 10.0, fromto) for g1, g2 in checker.pairs]
        assert np.all(bounds <= np.maximum(exact, 0.0) + 1e-9)
        np.testing.assert_allclose(checker.pair_distances(data), np.minimum(exact, 10.0))
        # the early-stopping smallest distance is the minimum over all pairs, bit for bit,
        # here and with the IK's own cap (where most pairs are beyond it)
        assert checker.distance(data) == checker.pair_distances(data).min()
        assert ik.checker.distance(data) == ik.checker.pair_distances(data).min()


def test_table_spec_is_validated(panda):
    with pytest.raises(RobotSpecError, match="half sizes"):
        TableSpec(center=(0, 0, 0), half_sizes=(0.5, -0.1, 0.1))
    with pytest.raises(RobotSpecError, match="3 entries"):
        TableSpec(center=(0, 0), half_sizes=(0.5, 0.5, 0.1))
    assert panda.spec.table.top == 0.0


# ---------------------------------------------------------------------------------- the servo


def _guarded_plan(timing: JointTiming, state: ServoState, target: np.ndarray):
    """JointTiming's plan, refused unless `check_plan_within_limits` passes: None if refused."""
    try:
        plan = timing.plan(state, target)
        check_plan_within_limits(plan, timing.spec)
    except TrajectoryError:
        return None
    return plan


def _assert_inside(timing: JointTiming, plan: CyclePlan) -> None:
    """Every servo setpoint and 200 samples of the whole trajectory within the limits, up to the
    POSITION_SLACK that JointTiming's last attempt and `check_plan_within_limits` allow: Ruckig's
    round-off at a limit, and the overshoot of a target at a limit that its time-optimal at-rest
    profile may make from a state that could stay inside (7.65e-8 m at the Panda gripper in the
    third @example below)."""
    spec = timing.spec
    q_ref, _, _ = timing.setpoints(plan)
    dense = np.array([plan.trajectory.at_time(t)[0] for t in np.linspace(0, plan.trajectory.duration, 200)])
    for samples in (q_ref, dense):
        assert np.all(samples >= spec.position_min - POSITION_SLACK)
        assert np.all(samples <= spec.position_max + POSITION_SLACK)


def _assert_not_carried_outside(spec, q, v, a) -> None:
    """The state of an accepted plan can stay within PREFERRED_SLACK of the limits: a state whose
    own motion carries it further out (`unavoidable_range`) is refused, not planned within the
    slack meant for round-off."""
    low, high = unavoidable_range(q, v, a, spec.acceleration_max, spec.jerk_max)
    assert np.all(low >= np.minimum(q, spec.position_min) - PREFERRED_SLACK)
    assert np.all(high <= np.maximum(q, spec.position_max) + PREFERRED_SLACK)


@settings(max_examples=150, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    gap=st.floats(0.0, 0.05),
    speed=st.floats(0.0, 1.0),
    target_gap=st.floats(0.0, 0.05),
    upper=st.booleans(),
)
# Panda: joint2 at its lower limit, at rest, accelerating out of it at 0.79 rad/s^2 (a state
# carried 2.3e-8 rad past the limit whatever the target): refused
@example(seed=510509, gap=0.0, speed=0.0, target_gap=0.0, upper=False)
# ALOHA: Ruckig raises RuckigError (no time-optimal profile for dof 7): a TrajectoryError
@example(seed=1223058946, gap=4.353194101968967e-10, speed=0.0, target_gap=4.895082474174983e-10, upper=False)
# Panda: the gripper can stop 6.9e-6 m inside; its time-optimal at-rest trajectory passes the
# limit by 7.65e-8 m on the way to its target there (within POSITION_SLACK)
@example(seed=3794941511, gap=0.0061259177843221825, speed=4.6633329889021714e-07,
         target_gap=6.216366659018779e-15, upper=False)  # fmt: skip
def test_guarded_plans_never_leave_the_position_limits(robot, seed, gap, speed, target_gap, upper):
    """States moving toward a limit from close by (any acceleration), targets on or near it:
    a plan that JointTiming and the extrema guard accept stays inside the limits (within
    POSITION_SLACK) at every servo setpoint and at 200 samples of the whole trajectory, and
    starts from a state that is not carried past a limit whatever the target."""
    spec = robot.spec
    timing = JointTiming(spec)
    rng = np.random.default_rng(seed)
    q_min, q_max = spec.position_min, spec.position_max
    direction = 1.0 if upper else -1.0
    limit = q_max if upper else q_min
    q = np.clip(limit - direction * gap * (q_max - q_min), q_min, q_max)
    v = direction * speed * spec.velocity_max * rng.uniform(0.5, 1.0, spec.n)
    a = rng.uniform(-1, 1, spec.n) * spec.acceleration_max
    target = np.clip(limit - direction * target_gap * (q_max - q_min), q_min, q_max)
    previous = np.clip(target - direction * spec.velocity_max * spec.control_period, q_min, q_max)
    plan = _guarded_plan(timing, ServoState(q=q, v=v, a=a, command=previous), target)
    if plan is not None:
        _assert_inside(timing, plan)
        _assert_not_carried_outside(spec, q, v, a)


def test_a_state_carried_past_a_limit_is_refused(panda):
    """Joint 2 at its lower limit, at rest, accelerating out of it: every jerk-limited trajectory
    passes the limit by 2 |a0|^3 / (3 j_max^2) = 2.3e-8 rad at the least, and Ruckig's at-rest
    trajectory does exactly that. It lies within POSITION_SLACK but is no round-off: JointTiming
    refuses the state instead of planning it within the slack meant for round-off."""
    spec = panda.spec
    a = np.array([8.877237400287823, -0.7876318955299177, 1.4603811764614738, 8.461471300464666,
                  11.440220699082852, 18.510354337185607, 0.2281369958167545, 0.7669373788190583])  # fmt: skip
    q = spec.position_min.copy()
    state = ServoState(q=q, v=np.zeros(spec.n), a=a, command=q + spec.velocity_max * spec.control_period)
    forced = 2 * abs(a[1]) ** 3 / (3 * spec.jerk_max[1] ** 2)
    low, _ = unavoidable_range(q, state.v, a, spec.acceleration_max, spec.jerk_max)
    assert low[1] == pytest.approx(q[1] - forced, abs=1e-15) and np.all(np.delete(low, 1) == np.delete(q, 1))
    otg, inp, trajectory = Ruckig(spec.n), InputParameter(spec.n), Trajectory(spec.n)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = spec.velocity_max, spec.acceleration_max, spec.jerk_max
    inp.current_position, inp.current_velocity, inp.current_acceleration = q, state.v, a
    inp.target_position, inp.target_velocity, inp.target_acceleration = q, np.zeros(spec.n), np.zeros(spec.n)
    inp.synchronization = Synchronization.No
    otg.calculate(inp, trajectory)
    reached, _ = trajectory_position_range(trajectory)
    assert PREFERRED_SLACK < q[1] - reached[1] < POSITION_SLACK
    assert q[1] - reached[1] == pytest.approx(forced, rel=1e-6)
    timing = JointTiming(spec)
    for run in (lambda: timing.plan(state, q), lambda: timing.run_checked(state, q[None])):
        with pytest.raises(TrajectoryError, match=r"carries \['joint2'\] past the position limits"):
            run()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_guarded_target_streams_never_leave_the_position_limits(robot, seed):
    """The servo's own states: a zig-zag stream of targets within v_max T per cycle, pushed
    into the limits, executed cycle by cycle; the stream stops at the first refused plan."""
    spec = robot.spec
    timing = JointTiming(spec)
    rng = np.random.default_rng(seed)
    state = ServoState.at_rest(robot.random_configuration(rng, margin=0.05))
    target = state.q.copy()
    step = spec.velocity_max * spec.control_period
    for _ in range(30):
        push = rng.uniform(-0.2, 1.0, spec.n) * np.sign(rng.uniform(-1, 1, spec.n))
        target = np.clip(target + push * step, spec.position_min, spec.position_max)
        plan = _guarded_plan(timing, state, target)
        if plan is None:
            return
        _assert_inside(timing, plan)
        state = plan.end_state()


#: A Panda servo state reached by such a stream (seed 0 of the stream above, cycle 21): joint 2
#: at 1.632 rad, 0.13 rad from its limit, moving at 0.30 rad/s toward it, easily brakeable; the
#: target 1.675 rad is inside the limits. Ruckig's synchronized trajectory reaches 1.8815 rad
#: (0.119 rad past the 1.7628 rad limit) while `Trajectory.position_extrema` reports 1.7569 rad.
_OVERSHOOT = {
    "q": [0.5345333275992056, 1.6323539690852498, 1.0825964060290212, -1.2445982279376873,
          -2.247218414471336, 2.2373418254785107, 1.3729063003565234, 0.0034194725263391344],
    "v": [-0.4210703404436891, 0.29552021584281424, -0.751082268509653, 0.08835768831877579,
          -0.07554829324314478, 0.028950670642328997, -0.4006524713256404, 0.0033788193889945934],
    "a": [15.0, 0.0, -10.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "command": [0.4673082954587107, 1.7628, 0.9580726914816657, -1.2045707803800307, -2.4531184921870137,
                2.2508861726316436, 1.2944997725929817, 0.0032053784158789134],
    "target": [0.48334236814880566, 1.6752305312347349, 1.0343410311909775, -1.3063034516285112,
               -2.451093347904441, 2.271764154373343, 1.384105023184703, 0.0011063606592170952],
}  # fmt: skip


def _raw_overshoot_trajectory(panda):
    """The trajectory Ruckig plans for the _OVERSHOOT state and target at its stream velocity."""
    spec = panda.spec
    timing = JointTiming(spec)
    state = ServoState(**{k: np.array(_OVERSHOOT[k]) for k in ("q", "v", "a", "command")})
    target = np.array(_OVERSHOOT["target"])
    otg, inp, trajectory = Ruckig(spec.n), InputParameter(spec.n), Trajectory(spec.n)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = spec.velocity_max, spec.acceleration_max, spec.jerk_max
    inp.minimum_duration = spec.control_period
    inp.current_position, inp.current_velocity, inp.current_acceleration = state.q, state.v, state.a
    inp.target_position, inp.target_acceleration = target, np.zeros(spec.n)
    inp.target_velocity = timing.stream_velocity(state.command, target)
    otg.calculate(inp, trajectory)
    return timing, state, target, trajectory


def test_extrema_guard_catches_what_ruckig_misreports(panda):
    _, _, target, trajectory = _raw_overshoot_trajectory(panda)
    reported = trajectory.position_extrema[1].max
    low, high = trajectory_position_range(trajectory)
    sampled = max(trajectory.at_time(t)[0][1] for t in np.linspace(0, trajectory.duration, 2000))
    assert reported < panda.spec.position_max[1] < sampled <= high[1] + 1e-12
    assert high[1] - sampled < 1e-5  # the exact range is tight
    with pytest.raises(TrajectoryError, match="joint2"):
        check_plan_within_limits(CyclePlan(trajectory, panda.spec.control_period, target), panda.spec)


def test_joint_timing_alone_refuses_the_overshoot(panda):
    """JointTiming checks the exact range near limits: from the same state it plans a trajectory
    that stays inside (its at-rest fallback), or raises; never the overshooting one."""
    timing, state, target, _ = _raw_overshoot_trajectory(panda)
    try:
        plan = timing.plan(state, target)
    except TrajectoryError:
        return
    low, high = trajectory_position_range(plan.trajectory)
    assert np.all(high <= panda.spec.position_max + 1e-9) and np.all(low >= panda.spec.position_min - 1e-9)
    check_plan_within_limits(plan, panda.spec)


def test_exact_range_contains_every_sample(robot):
    spec = robot.spec
    timing = JointTiming(spec)
    rng = np.random.default_rng(6)
    for _ in range(20):
        q = robot.random_configuration(rng, margin=0.1)
        state = ServoState(q=q, v=rng.uniform(-0.8, 0.8, spec.n) * spec.velocity_max,
                           a=rng.uniform(-0.8, 0.8, spec.n) * spec.acceleration_max, command=q)  # fmt: skip
        target = np.clip(q + rng.uniform(-0.3, 0.3, spec.n), spec.position_min, spec.position_max)
        try:
            trajectory = timing.plan(state, target).trajectory
        except TrajectoryError:  # a state that cannot stay inside the limits
            continue
        low, high = trajectory_position_range(trajectory)
        samples = np.array([trajectory.at_time(t)[0] for t in np.linspace(0, trajectory.duration, 300)])
        assert np.all(samples >= low - 1e-9) and np.all(samples <= high + 1e-9)
        np.testing.assert_allclose(samples.min(axis=0), low, atol=1e-4)
        np.testing.assert_allclose(samples.max(axis=0), high, atol=1e-4)


def test_plan_check_catches_an_overshooting_trajectory(panda):
    """A raw Ruckig trajectory braking too late overshoots the limit: the check raises."""
    spec = panda.spec
    otg, inp, trajectory = Ruckig(spec.n), InputParameter(spec.n), Trajectory(spec.n)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = spec.velocity_max, spec.acceleration_max, spec.jerk_max
    inp.current_position = spec.position_max - 0.001
    inp.current_velocity = spec.velocity_max * 0.9
    inp.current_acceleration = np.zeros(spec.n)
    inp.target_position = spec.position_max
    inp.target_velocity = np.zeros(spec.n)
    inp.target_acceleration = np.zeros(spec.n)
    otg.calculate(inp, trajectory)
    plan = CyclePlan(trajectory=trajectory, period=spec.control_period, target=spec.position_max)
    with pytest.raises(TrajectoryError, match="outside the position limits"):
        check_plan_within_limits(plan, spec)
