"""The frozen rollout against MuJoCo ground truth, and its input checks.

Tolerances (above the errors in docs/NOTES.md, "Measured accuracy of the rollout"): on 200
random requests per robot with k = 1..8, the measured joint positions at the handoff stay within
2e-3 rad (or m, gripper) of the rollout's prediction, and the end effectors within 2 mm. The rollout's prediction equals the servo's own
setpoint state exactly: both run the same Ruckig parameterization.
"""

import dataclasses

import mujoco
import numpy as np
import pytest

from bicpo_wbc.runtime.rollout import HandoffRollout, RolloutError
from controllers.servo import MujocoServo
from controllers.timing import ServoState
from robots import mujoco_frame_pose

JOINT_TOLERANCE = 2e-3  # rad (m for grippers)
POSITION_TOLERANCE = 2e-3  # m


def _random_request(robot, servo, rng):
    """A collision-free moving start state and k random outgoing commands within limits."""
    spec = robot.spec
    while True:
        q0 = robot.random_configuration(rng, margin=0.15)
        v0 = rng.uniform(-0.3, 0.3, spec.n) * spec.velocity_max
        command = np.clip(q0 + v0 * spec.control_period, spec.position_min, spec.position_max)
        servo.reset(q0, v0, command)
        if servo.data.ncon == 0:
            break
    k = int(rng.integers(1, 9))
    steps = rng.uniform(-0.6, 0.6, (k, spec.n)) * spec.velocity_max * spec.control_period
    commands = np.clip(command + np.cumsum(steps, axis=0), spec.position_min, spec.position_max)
    return servo.state, commands


def test_rollout_predicts_the_mujoco_handoff(robot):
    servo = MujocoServo(robot)
    rollout = HandoffRollout(robot)
    rng = np.random.default_rng(7)
    joint_errors, position_errors, contact_free = [], [], 0
    while contact_free < 200:
        state, commands = _random_request(robot, servo, rng)
        predicted = rollout.roll(state, commands)
        touched = False
        for command in commands:
            servo.execute(command)
            touched |= servo.data.ncon > 0
        # the prediction is the servo's own setpoint state, bit for bit
        np.testing.assert_array_equal(predicted.handoff.q, servo.state.q)
        np.testing.assert_array_equal(predicted.handoff.v, servo.state.v)
        if touched:  # a self-collision is physics the rollout does not model
            continue
        contact_free += 1
        joint_errors.append(np.abs(servo.measured_q() - predicted.handoff.q).max())
        mujoco.mj_kinematics(servo.model, servo.data)
        for ee, pose in zip(robot.spec.end_effectors, predicted.ee_poses):
            actual = mujoco_frame_pose(servo.model, servo.data, ee.frame)
            position_errors.append(np.linalg.norm(actual[:3, 3] - pose[:3, 3]))
    assert max(joint_errors) <= JOINT_TOLERANCE
    assert max(position_errors) <= POSITION_TOLERANCE


def test_handoff_features_are_the_rolled_state_and_its_delta(panda):
    rollout = HandoffRollout(panda)
    state = ServoState.at_rest(panda.spec.home)
    commands = panda.spec.home + np.outer(np.arange(1, 5), np.r_[np.full(7, 0.02), -0.002])
    handoff = rollout.roll(state, commands)
    n = panda.spec.n
    assert handoff.k == 4
    assert handoff.features.shape == (6 * n,)
    np.testing.assert_array_equal(handoff.features[: 3 * n], handoff.handoff.vector())
    np.testing.assert_array_equal(handoff.delta, handoff.handoff.vector() - state.vector())
    np.testing.assert_array_equal(handoff.handoff.command, commands[-1])
    np.testing.assert_allclose(handoff.ee_poses, panda.fk(handoff.handoff.q))
    assert np.all(handoff.delta[:7] > 0)  # it moved along the commands
    np.testing.assert_array_equal(handoff.before_last, commands[-2])
    one = rollout.roll(state, commands[:1])  # k = 1: the command before u_r is the request's own
    np.testing.assert_array_equal(one.before_last, state.command)


def test_batched_rollout_equals_single_rollouts(aloha):
    rollout = HandoffRollout(aloha)
    rng = np.random.default_rng(3)
    spec = aloha.spec
    batch, k = 5, 3
    q = np.stack([aloha.random_configuration(rng, margin=0.2) for _ in range(batch)])
    v = rng.uniform(-0.2, 0.2, (batch, spec.n)) * spec.velocity_max
    a = np.zeros_like(q)
    steps = rng.uniform(-0.5, 0.5, (batch, k, spec.n)) * spec.velocity_max * spec.control_period
    commands = np.clip(q[:, None] + np.cumsum(steps, axis=1), spec.position_min, spec.position_max)
    rolled = rollout.roll_batch(q, v, a, q, commands)
    assert rolled.features.shape == (batch, 6 * spec.n)
    assert rolled.ee_poses.shape == (batch, 2, 4, 4)
    for b in range(batch):
        single = rollout.roll(ServoState(q=q[b], v=v[b], a=a[b], command=q[b]), commands[b])
        np.testing.assert_array_equal(rolled.features[b], single.features)


@pytest.mark.parametrize(
    ("commands", "message"),
    [
        (np.zeros((0, 8)), "k = 0"),
        (np.zeros((3, 7)), r"expected \(k, 8\)"),
        (np.full((2, 8), np.nan), r"outgoing commands \[0, 1\] contain non-finite"),
        (np.tile(np.r_[np.zeros(7), 0.5], (2, 1)), "outgoing command 0 outside the position limits"),
    ],
)
def test_bad_commands_name_the_problem(panda, commands, message):
    rollout = HandoffRollout(panda)
    with pytest.raises(RolloutError, match=message):
        rollout.roll(ServoState.at_rest(panda.spec.home), commands)


def test_bad_request_state_is_rejected(panda):
    rollout = HandoffRollout(panda)
    state = ServoState.at_rest(panda.spec.home)
    broken = ServoState(q=state.q, v=np.full(8, np.inf), a=state.a, command=state.command)
    with pytest.raises(RolloutError, match="request state: state.v is non-finite"):
        rollout.roll(broken, np.tile(panda.spec.home, (2, 1)))


@pytest.mark.parametrize("field", ["q", "command"])
def test_a_request_state_outside_the_limits_is_rejected_with_its_excess(panda, field):
    """The last command u_{r-1} is part of the state: one beyond a limit is rejected like q, and
    the message shows the value to every digit and by how much it is out."""
    rollout = HandoffRollout(panda)
    state = ServoState.at_rest(panda.spec.home)
    outside = panda.spec.home.copy()
    outside[0] = panda.spec.position_max[0] + 3e-7  # 2.8973003: "2.8973" at 6 digits
    broken = dataclasses.replace(state, **{field: outside})
    message = (
        rf"request state: state\.{field} outside the position limits: "
        r"joint1=2\.8973003 not in \[-2\.8973, 2\.8973\] \(3\.0e-07 above\)"
    )
    with pytest.raises(RolloutError, match=message):
        rollout.roll(broken, np.tile(panda.spec.home, (2, 1)))
    within_slack = panda.spec.home.copy()
    within_slack[0] = panda.spec.position_max[0] + 5e-8  # round-off within POSITION_SLACK passes
    rollout.roll(dataclasses.replace(state, **{field: within_slack}), np.tile(panda.spec.home, (2, 1)))


@pytest.mark.parametrize(
    "commands", [np.zeros((2, 8)).astype(str), [[0.0] * 8, [0.0] * 7], np.full((2, 8), None), np.zeros((2, 8), complex)]
)
def test_non_numeric_commands_raise_the_rollouts_error(panda, commands):
    rollout = HandoffRollout(panda)
    with pytest.raises(RolloutError, match="not an array of real numbers"):
        rollout.roll(ServoState.at_rest(panda.spec.home), commands)
    with pytest.raises(RolloutError, match="not an array of real numbers"):
        rollout.roll_batch(*np.zeros((4, 1, 8)), commands=np.full((1, 2, 8), "a"))


def test_target_limit_errors_show_the_excess(panda):
    from controllers.errors import InvalidTargetError
    from controllers.timing import JointTiming

    target = panda.spec.home.copy()
    target[3] = panda.spec.position_min[3] - 1.5e-7
    message = r"joint4=-3\.07180015 not in \[-3\.0718, -0\.0698\] \(1\.5e-07 below\)"
    with pytest.raises(InvalidTargetError, match=message):
        JointTiming(panda.spec).check_target(target)


def _detailed_outcome(rollout, state, commands):
    """What the per-part checks (`_check_state`, `_check_commands`) say: None or the message."""
    try:
        rollout._check_state(state)
        rollout._check_commands(commands)
    except RolloutError as error:
        return str(error)
    return None


def test_the_stacked_request_check_accepts_exactly_what_the_detailed_checks_accept(robot):
    """`roll` checks the request state and the commands in one comparison and leaves them to the
    detailed checks only when it fails: at each bound and one ulp beyond it, in every field, the
    stacked check accepts a request exactly when those checks do, and roll then raises their
    error or plans."""
    spec = robot.spec
    rollout = HandoffRollout(robot)
    home = ServoState.at_rest(spec.home)
    commands = np.tile(spec.home, (3, 1))
    low, high = rollout.timing.state_bounds
    rng = np.random.default_rng(4)
    checked = {True: 0, False: 0}
    for row in range(4 + len(commands)):
        for bounds, direction in ((low, -np.inf), (high, np.inf)):
            channel = int(rng.integers(spec.n))
            edge = bounds[row if row < 4 else 0][channel]  # a command meets the bounds of q
            for value in (edge, np.nextafter(edge, direction)):
                fields = [home.q.copy(), home.v.copy(), home.a.copy(), home.command.copy()]
                rolled = commands.copy()
                (fields[row] if row < 4 else rolled[row - 4])[channel] = value
                state = ServoState(*fields)
                passes = rollout._request_passes(state, rolled)
                expected = _detailed_outcome(rollout, state, rolled)
                assert passes == (expected is None)
                checked[passes] += 1
                if expected is not None:
                    with pytest.raises(RolloutError) as raised:
                        rollout.roll(state, rolled)
                    assert str(raised.value) == expected
    assert checked[True] and checked[False]
