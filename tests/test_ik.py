"""The IK layer: action layout, 6D rotations, tracking of reachable chunks, joint mode, reports,
typed errors, and the fallbacks when the QP misbehaves."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import mink
import numpy as np
import pytest

import robots
from controllers.errors import ControllerError
from controllers.ik import ChunkIK, IKConfig
from controllers.safety import Clamp, IKConfigError, InvalidChunkError, InvalidSeedError, NonFiniteInputError
from controllers.timing import JointTiming, ServoState
from controllers.task_space import (
    rotation_angle,
    rotation_from_6d,
    rotation_to_6d,
    task_space_chunk,
    task_space_layout,
)
from robots.spec import TABLE_GEOM

#: Tracking tolerances on reachable chunks (the IK's own feasibility tolerances are 2 mm and
#: 10 mrad per waypoint): median and 95th percentile over all waypoints.
POSITION_MEDIAN, POSITION_P95 = 2e-4, 1e-3  # m
ORIENTATION_MEDIAN, ORIENTATION_P95 = 1e-3, 3e-3  # rad


@pytest.fixture(scope="module")
def iks(panda, aloha):
    return {"panda": ChunkIK(panda), "aloha": ChunkIK(aloha)}


def reachable_chunks(ik, rng, count, horizon=16, speed=0.25):
    """Task-space chunks from FK of random walks (joint steps up to `speed` v_max T) that keep
    every checked pair 5 mm beyond what the QP keeps; returns [(chunk, seed, walk), ...]."""
    spec = ik.spec
    step = spec.velocity_max * spec.control_period
    width = spec.position_max - spec.position_min
    clearance = ik.config.min_distance + ik.config.collision_margin + 0.005
    out = []
    while len(out) < count:
        seed = np.clip(spec.home + rng.uniform(-0.15, 0.15, spec.n) * width, spec.position_min, spec.position_max)
        walk = np.clip(seed + np.cumsum(rng.uniform(-speed, speed, (horizon, spec.n)) * step, axis=0),
                       spec.position_min, spec.position_max)  # fmt: skip
        if min(ik.collision_distance(q) for q in (seed, *walk)) >= clearance:
            out.append((task_space_chunk(ik.robot, walk), seed, walk))
    return out


# ---------------------------------------------------------------------------------- layout


def test_task_space_layouts(panda, aloha):
    layout = task_space_layout(panda.spec)
    assert layout.dim == 10 and len(layout.arms) == 1
    (arm,) = layout.arms
    assert (arm.end_effector, arm.arm_channels, arm.gripper_channel) == ("tcp", tuple(range(7)), 7)
    assert (arm.position, arm.rotation, arm.gripper) == (slice(0, 3), slice(3, 9), slice(9, 10))
    layout = task_space_layout(aloha.spec)
    assert layout.dim == 20
    left, right = layout.arms
    assert (left.end_effector, left.arm_channels, left.gripper_channel, left.offset) == ("left", tuple(range(6)), 6, 0)
    assert (right.end_effector, right.arm_channels, right.gripper_channel, right.offset) == (
        "right", tuple(range(7, 13)), 13, 10
    )  # fmt: skip
    names = layout.column_names()
    assert len(names) == 20 and names[0] == "left/x" and names[9] == "left/gripper" and names[19] == "right/gripper"


def test_task_space_chunk_is_forward_kinematics(robot):
    rng = np.random.default_rng(0)
    joints = np.stack([robot.random_configuration(rng, margin=0.1) for _ in range(3)])
    chunk = task_space_chunk(robot, joints)
    layout = task_space_layout(robot.spec)
    assert chunk.shape == (3, layout.dim)
    for q, row in zip(joints, chunk):
        for arm, pose in zip(layout.arms, robot.fk(q)):
            np.testing.assert_allclose(row[arm.position], pose[:3, 3])
            np.testing.assert_allclose(rotation_from_6d(row[arm.rotation]), pose[:3, :3], atol=1e-12)
            assert row[arm.gripper.start] == q[arm.gripper_channel]


def test_the_task_space_representation_loads_no_mink():
    """Encoding a task-space chunk and decoding its rotations, in a fresh interpreter, loads
    neither mink nor the IK's QP solvers."""
    code = (
        "import sys, numpy as np, robots\n"
        "from controllers.task_space import rotation_from_6d, task_space_chunk, task_space_layout\n"
        "robot = robots.load_robot('aloha')\n"
        "layout = task_space_layout(robot.spec)\n"
        "chunk = task_space_chunk(robot, robot.spec.home[None])\n"
        "rotation_from_6d(chunk[:, layout.arms[0].rotation])\n"
        "print(sorted(m for m in ('mink', 'qpsolvers', 'daqp') if m in sys.modules))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


# ---------------------------------------------------------------------------------- rotations


def test_6d_rotation_round_trip_and_gram_schmidt():
    rng = np.random.default_rng(1)
    quaternions = rng.normal(size=(20, 4))
    rotations = np.stack([mink.SO3(wxyz=q / np.linalg.norm(q)).as_matrix() for q in quaternions])
    np.testing.assert_allclose(rotation_from_6d(rotation_to_6d(rotations)), rotations, atol=1e-12)
    # scaled, skewed and huge columns still give the same rotation
    r6 = rotation_to_6d(rotations)
    skewed = np.concatenate([r6[:, :3] * 3.0, r6[:, 3:] * 1e300 + r6[:, :3] * 1e299], axis=1)
    np.testing.assert_allclose(rotation_from_6d(skewed), rotations, atol=1e-9)
    assert rotation_angle(rotations[0], rotations[0]) < 1e-7
    turn = mink.SO3.exp(np.array([0.0, 0.0, 0.3])).as_matrix()
    assert rotation_angle(rotations[0], rotations[0] @ turn) == pytest.approx(0.3)


@pytest.mark.parametrize(
    "r6, error",
    [
        (np.zeros(6), InvalidChunkError),
        (np.array([1.0, 0, 0, 2.0, 0, 0]), InvalidChunkError),
        (np.array([1.0, 0, 0, 0, np.nan, 0]), NonFiniteInputError),
    ],
)
def test_degenerate_6d_rotations_raise(r6, error):
    with pytest.raises(error):
        rotation_from_6d(r6)


# ---------------------------------------------------------------------------------- tracking


@pytest.mark.parametrize("name", ["panda", "aloha"])
def test_reachable_chunks_are_tracked(iks, name):
    """Median and p95 position / orientation error on reachable chunks stay within tolerance,
    every chunk is valid, and nothing but gripper, collision and velocity flags is raised."""
    ik = iks[name]
    reports = []
    for chunk, seed, _ in reachable_chunks(ik, np.random.default_rng(2), count=8):
        result = ik.solve(chunk, seed)
        assert result.valid, result.infeasible
        reports.extend(result.reports)
    position = np.array([r.position_residual for r in reports])
    orientation = np.array([r.orientation_residual for r in reports])
    assert np.median(position) <= POSITION_MEDIAN and np.percentile(position, 95) <= POSITION_P95
    assert np.median(orientation) <= ORIENTATION_MEDIAN and np.percentile(orientation, 95) <= ORIENTATION_P95
    assert not any(r.flags & (Clamp.HOLD | Clamp.CORRECTED | Clamp.SOLVER_FAILURE) for r in reports)


@pytest.mark.parametrize("name", ["panda", "aloha"])
def test_osqp_tracks_like_daqp(name, iks):
    ik = iks[name]
    osqp = ChunkIK(ik.robot, IKConfig(solver="osqp"))
    (chunk, seed, _), = reachable_chunks(ik, np.random.default_rng(3), count=1, horizon=6)
    result = osqp.solve(chunk, seed)
    assert result.valid
    assert max(r.position_residual for r in result.reports) <= 1e-3


def test_a_chunk_at_the_seed_needs_no_iteration(iks, robot):
    ik = iks[robot.spec.name]
    chunk = task_space_chunk(robot, np.tile(robot.spec.home, (3, 1)))
    result = ik.solve(chunk, robot.spec.home)
    assert result.valid
    np.testing.assert_allclose(result.targets, np.tile(robot.spec.home, (3, 1)), atol=1e-12)
    for report in result.reports:
        assert report.iterations == 0 and report.step_ratio == 0.0 and report.joint_residual is None
        assert report.position_residual < 1e-9 and report.limit_distance > 0


def test_the_gripper_is_clamped_and_rate_limited(iks, robot):
    ik = iks[robot.spec.name]
    spec = robot.spec
    chunk = task_space_chunk(robot, np.tile(spec.home, (4, 1)))
    g = ik.layout.arms[0].gripper_channel
    chunk[:, ik.layout.arms[0].gripper.start] = spec.position_min[g] - 1.0  # far below its closed end
    result = ik.solve(chunk, spec.home)
    step = spec.velocity_max[g] * spec.control_period
    expected = np.maximum(spec.home[g] - step * np.arange(1, 5), spec.position_min[g])
    np.testing.assert_allclose(result.targets[:, g], expected, atol=1e-12)
    assert all(r.flags & Clamp.GRIPPER for r in result.reports)
    assert result.valid  # the gripper never makes a waypoint infeasible


# ---------------------------------------------------------------------------------- joint mode


def test_joint_mode_passes_safe_requests_through(iks, robot):
    ik = iks[robot.spec.name]
    _, seed, walk = reachable_chunks(ik, np.random.default_rng(4), count=1, horizon=8)[0]
    result = ik.project(walk, seed)
    assert result.valid
    np.testing.assert_allclose(result.targets, walk, atol=1e-6)
    assert all(r.joint_residual <= 1e-6 and r.position_residual < 1e-5 for r in result.reports)


def test_joint_mode_projects_jumps_and_limits(iks, robot):
    ik = iks[robot.spec.name]
    spec = robot.spec
    request = np.tile(spec.home, (3, 1))
    arm = ik.layout.arms[0].arm_channels[0]
    request[0, arm] += 10 * spec.velocity_max[arm] * spec.control_period  # a jump
    request[1:, arm] = spec.position_max[arm] + 1.0  # beyond the limit
    result = ik.project(request, spec.home)
    assert not result.valid and result.infeasible == (0, 1, 2)
    assert result.reports[0].flags & Clamp.VELOCITY_LIMIT
    assert result.targets[0, arm] == pytest.approx(spec.home[arm] + spec.velocity_max[arm] * spec.control_period)
    assert result.reports[0].joint_residual == pytest.approx(9 * spec.velocity_max[arm] * spec.control_period)


def test_mapper_returns_targets_and_validity(iks, robot):
    ik = iks[robot.spec.name]
    chunk = task_space_chunk(robot, np.tile(robot.spec.home, (2, 1)))
    targets, valid = ik.mapper("task")(chunk, robot.spec.home)
    assert targets.shape == (2, robot.spec.n) and valid is True
    targets, valid = ik.mapper("joint")(np.tile(robot.spec.home, (2, 1)), robot.spec.home)
    assert valid is True
    with pytest.raises(IKConfigError):
        ik.mapper("cartesian")


# ---------------------------------------------------------------------------------- errors


def test_bad_chunks_and_seeds_raise_typed_errors(iks, robot):
    ik = iks[robot.spec.name]
    spec, d_a = robot.spec, ik.layout.dim
    chunk = task_space_chunk(robot, np.tile(spec.home, (2, 1)))
    for bad in (chunk[0], chunk[:, :-1], np.zeros((0, d_a))):
        with pytest.raises(InvalidChunkError, match="shape"):
            ik.solve(bad, spec.home)
    broken = chunk.copy()
    broken[1, 4] = np.inf
    with pytest.raises(NonFiniteInputError, match="waypoint 1, column 4"):
        ik.solve(broken, spec.home)
    degenerate = chunk.copy()
    degenerate[1, ik.layout.arms[-1].rotation] = 0.0
    with pytest.raises(InvalidChunkError, match="zero column"):
        ik.solve(degenerate, spec.home)
    outside = spec.home.copy()
    outside[0] = spec.position_max[0] + 0.1
    for seed, match in ((spec.home[:-1], "shape"), (np.full(spec.n, np.nan), "non-finite"), (outside, "limits")):
        with pytest.raises(InvalidSeedError, match=match):
            ik.solve(chunk, seed)
    for error in (InvalidChunkError, NonFiniteInputError, InvalidSeedError):
        assert issubclass(error, ValueError) and issubclass(error, ControllerError)


def test_a_seed_in_collision_is_refused(iks, panda):
    ik = iks["panda"]
    q = panda.spec.home.copy()
    q[1], q[3] = 1.7, -0.3  # the arm folded down into the table
    assert ik.collision_distance(q) < ik.config.min_distance
    with pytest.raises(InvalidSeedError, match="minimum distance"):
        ik.check_seed(q)


@pytest.mark.parametrize(
    "field, value",
    [("solver", "quadprog"), ("iterations", 0), ("position_tolerance", 0.0), ("damping", np.nan),
     ("collision_gain", 1.5), ("detection_distance", 0.01), ("posture", "zero"), ("seed", "state")],
)  # fmt: skip
def test_config_is_validated(field, value):
    with pytest.raises(IKConfigError, match=field if field != "detection_distance" else "detection"):
        IKConfig(**{field: value})


# ---------------------------------------------------------------------------------- fallbacks


def test_hold_when_the_qp_ignores_collisions(panda):
    """With the QP's collision rows removed, a chunk into the table is still held safe by the
    mj_geomDistance verification: the waypoints that would come too close hold."""
    ik = ChunkIK(panda)
    ik._collision.compute_qp_inequalities = lambda configuration, dt: mink.Constraint()
    seed = panda.spec.home
    chunk = task_space_chunk(panda, np.tile(seed, (30, 1)))
    chunk[:, 2] = ik.table.top - 0.1
    result = ik.solve(chunk, seed)
    assert any(r.flags & Clamp.HOLD for r in result.reports)
    assert all(ik.collision_distance(q) >= ik.config.min_distance for q in result.targets)
    assert not result.valid


def test_solver_failure_and_wild_solutions_are_contained(panda):
    ik = ChunkIK(panda)
    seed = panda.spec.home
    goal = seed.copy()
    goal[:7] += 0.05
    chunk = task_space_chunk(panda, np.tile(goal, (2, 1)))
    ik._solve_qp = lambda tasks, lower, upper: None
    result = ik.solve(chunk, seed)
    np.testing.assert_array_equal(result.targets, np.tile(seed, (2, 1)))
    assert all(r.flags & Clamp.HOLD and r.flags & Clamp.SOLVER_FAILURE for r in result.reports)
    ik._solve_qp = lambda tasks, lower, upper: np.full(len(lower), 1e6)
    result = ik.solve(chunk, seed)
    step = panda.spec.velocity_max * panda.spec.control_period
    assert np.all(np.abs(result.targets[0] - seed) <= step + 1e-12)
    assert result.reports[0].flags & Clamp.CORRECTED


def test_the_ik_model_has_the_table(iks):
    ik = iks["aloha"]
    table = ik.model.geom(TABLE_GEOM)
    np.testing.assert_allclose(table.size, (0.61, 0.37, 0.1))
    np.testing.assert_allclose(ik.model.geom_pos[table.id], (0.0, 0.0, -0.1009))
    assert ik.table.top == pytest.approx(-0.0009)
    assert robots.load_robot("aloha").mj_model.ngeom == ik.model.ngeom - 1


def test_a_robots_own_ik_config_comes_from_its_spec(panda, aloha):
    assert IKConfig.for_robot(panda.spec) == IKConfig()
    config = IKConfig.for_robot(aloha.spec, position_tolerance=0.02)
    assert (config.min_distance, config.collision_margin, config.damping) == (0.0005, 0.0015, 1e-2)
    assert config.seed == "command" and IKConfig.for_robot(panda.spec).seed == "setpoint"
    assert config.position_tolerance == 0.02 and config.orientation_tolerance == IKConfig().orientation_tolerance
    with pytest.raises(IKConfigError, match=r"names no IKConfig field: \['min_distanse'\]"):
        IKConfig.for_robot(dataclasses.replace(panda.spec, ik={"min_distanse": 0.01}))
    with pytest.raises(IKConfigError, match="min_distance must be finite"):
        IKConfig.for_robot(dataclasses.replace(panda.spec, ik={"min_distance": -1.0}))


# ---------------------------------------------------------------------------------- handoff seed

#: An ALOHA handover expert's chunk (H = 16, task space), its handoff setpoint q_{r+k} and last
#: outgoing command u_{r+k-1}, recorded at the first chunk the IK refused when it mapped from the
#: setpoint (handover, scene seed 0, k = 4, cycle 512): the servo's setpoint lagged the commands
#: by 0.063 rad on the left wrist angle, so the chunk's first waypoint, which continues the
#: commands, lay beyond v_max T of the setpoint.
CONTINUATION = Path(__file__).parent / "data" / "aloha_handover_continuation.json"


def test_a_chunk_that_continues_the_commands_is_mapped_from_the_last_command(aloha):
    recorded = json.loads(CONTINUATION.read_text())
    chunk, q, command = (np.array(recorded[k]) for k in ("chunk", "q", "command"))
    spec = aloha.spec
    ik = ChunkIK(aloha, IKConfig.for_robot(spec))
    step = spec.velocity_max * spec.control_period
    assert np.abs(chunk[0, :3] - task_space_chunk(aloha, command)[0, :3]).max() < 3e-3  # it continues u_{r+k-1}

    from_setpoint = ChunkIK(aloha, IKConfig.for_robot(spec, seed="setpoint")).mapper("task")
    assert not from_setpoint(chunk, q, command)[1]  # the box about the lagging setpoint refuses it

    targets, valid = ik.mapper("task")(chunk, q, command)
    assert valid
    np.testing.assert_array_equal(targets, ik.solve(chunk, command).targets)
    assert np.all((targets >= spec.position_min) & (targets <= spec.position_max))
    steps = np.abs(np.diff(np.vstack([command, targets]), axis=0))
    assert np.all(steps <= step * (1 + 1e-9))
    assert min(ik.collision_distance(t) for t in targets) >= ik.config.min_distance
    assert ik.handoff_seed(q, None) is q  # a caller without the command maps from the setpoint


def test_the_panda_maps_from_the_setpoint_whatever_the_command(iks, panda):
    """Panda's IK config keeps seed "setpoint": the mapper ignores the command, bit for bit."""
    ik = iks["panda"]
    rng = np.random.default_rng(3)
    seed = panda.spec.home
    step = panda.spec.velocity_max * panda.spec.control_period
    joints = seed + np.cumsum(rng.uniform(-0.5, 0.5, (8, panda.spec.n)) * step, axis=0)
    chunk = task_space_chunk(panda, np.clip(joints, panda.spec.position_min, panda.spec.position_max))
    command = seed + 0.5 * step
    mapper = ik.mapper("task")
    with_command, without = mapper(chunk, seed, command), mapper(chunk, seed)
    np.testing.assert_array_equal(with_command[0], without[0])
    np.testing.assert_array_equal(with_command[0], ik.solve(chunk, seed).targets)
    assert with_command[1] == without[1]


# ---------------------------------------------------------------------------------- stream bound


def _servo_lag(robot, seed, targets):
    """Largest lag of the servo's setpoint behind the targets (H, n) over the arm joints, in steps
    v_max T, the targets executed one per control cycle by JointTiming from rest at `seed`."""
    spec = robot.spec
    timing, step = JointTiming(spec), spec.velocity_max * spec.control_period
    arm = [c for a in task_space_layout(spec).arms for c in a.arm_channels]
    state, lag = ServoState.at_rest(seed), 0.0
    for target in targets:
        state = timing.step(state, target)
        lag = max(lag, float((np.abs(state.q - target)[arm] / step[arm]).max()))
    return lag


def test_a_chunk_5_cm_off_leaves_the_servo_behind_unless_the_stream_is_bounded(panda):
    """From rest, a chunk whose waypoints all lie 5 cm off the seed's pose: the IK's targets jump
    to full speed at once and the servo's setpoint falls more than a step behind them; with the
    stream bound the setpoint stays within a fraction of a step of every target."""
    spec = panda.spec
    seed = spec.home.copy()
    chunk = np.repeat(task_space_chunk(panda, seed[None]), 16, axis=0)
    chunk[:, 0] += 0.05
    free = ChunkIK(panda, IKConfig(seed="command"))
    bounded = ChunkIK(panda, IKConfig(seed="command", stream_acceleration=0.5))
    assert bounded.handoff_step(seed, seed) is not None and free.handoff_step(seed, seed) is None
    unbounded_targets = free.solve(chunk, seed).targets
    bounded_result = bounded.solve(chunk, seed, bounded.handoff_step(seed, seed))
    assert _servo_lag(panda, seed, unbounded_targets) > 1.0
    assert _servo_lag(panda, seed, bounded_result.targets) < 0.5
    final = bounded_result.reports[-1]  # the bounded stream still gets there within the chunk
    assert final.feasible and final.position_residual < 1e-4


def test_stream_bound_holds_every_step_change_and_the_first_continues_the_stream(panda):
    spec = panda.spec
    c = 0.5
    ik = ChunkIK(panda, IKConfig(seed="command", stream_acceleration=c))
    arm = list(task_space_layout(spec).arms[0].arm_channels)
    bound = c * spec.acceleration_max * spec.control_period**2
    rng = np.random.default_rng(7)
    for chunk, seed, walk in reachable_chunks(ik, rng, 4, speed=0.9):
        previous = seed - rng.uniform(-0.5, 0.5, spec.n) * spec.velocity_max * spec.control_period
        mapper_targets, _ = ik.mapper("task", accept_infeasible=True)(chunk, walk[0], seed, previous)
        targets = ik.solve(chunk, seed, seed - previous).targets
        np.testing.assert_array_equal(mapper_targets, targets)  # the mapper maps from the command
        steps = np.diff(np.vstack([previous, seed, targets]), axis=0)
        change = np.abs(np.diff(steps, axis=0))[:, arm]
        assert np.all(change <= bound[arm] * (1 + 1e-9) + 1e-12)
        assert np.all(np.abs(steps[1:]) <= spec.velocity_max * spec.control_period * (1 + 1e-9))
        assert np.all((targets >= spec.position_min) & (targets <= spec.position_max))
        assert min(ik.collision_distance(t) for t in targets) >= ik.config.min_distance  # moved ones verified


def test_stream_bound_keeps_the_ik_path_where_no_bounded_path_exists(panda):
    """A stream heading into joint 4's upper limit faster than the bound lets it brake: no path
    keeps both, so that joint keeps the IK's own path (inside the limits), not flagged."""
    spec = panda.spec
    bounded = ChunkIK(panda, IKConfig(seed="command", stream_acceleration=0.5))
    free = ChunkIK(panda, IKConfig(seed="command"))
    seed = spec.home.copy()
    j = 3
    seed[j] = spec.position_max[j] - 0.01
    step = np.zeros(spec.n)
    step[j] = 0.9 * spec.velocity_max[j] * spec.control_period
    chunk = np.repeat(task_space_chunk(panda, seed[None]), 4, axis=0)
    result = bounded.solve(chunk, seed, step)
    np.testing.assert_array_equal(result.targets, free.solve(chunk, seed).targets)
    assert np.all(result.targets[:, j] <= spec.position_max[j])
    assert not any(report.flags & Clamp.STREAM for report in result.reports)


def test_stream_bound_leaves_a_chunk_that_keeps_it_bit_for_bit(panda):
    """A slow reachable chunk already keeps the bound: the same targets and reports as without."""
    bounded = ChunkIK(panda, IKConfig(seed="command", stream_acceleration=0.5))
    free = ChunkIK(panda, IKConfig(seed="command"))
    rng = np.random.default_rng(11)
    for chunk, seed, walk in reachable_chunks(free, rng, 3, speed=0.02):
        with_bound = bounded.solve(chunk, seed, np.zeros(panda.spec.n))
        without = free.solve(chunk, seed)
        np.testing.assert_array_equal(with_bound.targets, without.targets)
        assert with_bound.reports == without.reports


def test_stream_bound_config_and_step_errors(panda):
    with pytest.raises(IKConfigError, match="seed = 'command'"):
        IKConfig(stream_acceleration=0.5)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(IKConfigError, match="stream_acceleration"):
            IKConfig(seed="command", stream_acceleration=bad)
    ik = ChunkIK(panda, IKConfig(seed="command", stream_acceleration=0.5))
    home = panda.spec.home
    assert ik.handoff_step(home, None) is None and ik.handoff_step(None, home) is None
    with pytest.raises(InvalidSeedError, match="stream step"):
        ik.handoff_step(home, np.full(panda.spec.n, np.nan))
