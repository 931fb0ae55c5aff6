"""Robot: Pinocchio and MuJoCo kinematics agree; Jacobians are the derivative of fk."""

import dataclasses

import mujoco
import numpy as np
import pytest

from robots import ConfigurationError, RobotSpecError, mujoco_frame_pose
from robots.model import Robot


def test_pinocchio_and_mujoco_agree_on_every_end_effector_pose(robot):
    model, data = robot.mj_model, mujoco.MjData(robot.mj_model)
    idx = robot.mj_indices
    rng = np.random.default_rng(0)
    worst_position, worst_rotation = 0.0, 0.0
    for _ in range(1000):
        q = robot.random_configuration(rng)
        data.qpos[idx.qpos] = q[idx.channel]
        mujoco.mj_kinematics(model, data)
        poses = robot.fk(q)
        for ee, pose in zip(robot.spec.end_effectors, poses):
            reference = mujoco_frame_pose(model, data, ee.frame)
            worst_position = max(worst_position, np.linalg.norm(pose[:3, 3] - reference[:3, 3]))
            worst_rotation = max(worst_rotation, np.abs(pose[:3, :3] - reference[:3, :3]).max())
    assert worst_position <= 1e-9
    assert worst_rotation <= 1e-9


def test_jacobian_is_the_derivative_of_fk(robot):
    rng = np.random.default_rng(1)
    q = robot.random_configuration(rng, margin=0.1)
    jac = robot.jacobians(q)
    eps = 1e-6
    for c in range(robot.spec.n):
        dq = np.zeros(robot.spec.n)
        dq[c] = eps
        plus, minus = robot.fk(q + dq), robot.fk(q - dq)
        linear = (plus[:, :3, 3] - minus[:, :3, 3]) / (2 * eps)
        np.testing.assert_allclose(jac[:, :3, c], linear, atol=1e-6)
        # angular: the skew part of dR R^T
        d_rot = (plus[:, :3, :3] - minus[:, :3, :3]) / (2 * eps)
        omega = np.einsum("eij,ekj->eik", d_rot, robot.fk(q)[:, :3, :3])
        angular = np.stack([omega[:, 2, 1], omega[:, 0, 2], omega[:, 1, 0]], axis=1)
        np.testing.assert_allclose(jac[:, 3:, c], angular, atol=1e-6)


def test_fk_velocity_is_jacobian_times_velocity(robot):
    rng = np.random.default_rng(2)
    q = robot.random_configuration(rng, margin=0.1)
    v = rng.uniform(-1, 1, robot.spec.n)
    np.testing.assert_allclose(robot.fk_velocity(q, v), robot.jacobians(q) @ v, atol=1e-12)


def test_the_gripper_channel_moves_both_fingers(panda):
    q = panda.spec.home.copy()
    q[-1] = 0.03
    full = panda.to_model_configuration(q)
    assert full[-1] == full[-2] == 0.03


@pytest.mark.parametrize(
    ("q", "message"),
    [
        (np.zeros(7), r"shape \(7,\)"),
        (np.full(8, np.nan), "non-finite"),
        (np.r_[np.zeros(3), -3.5, np.zeros(4)], "joint4=-3.5 not in"),
    ],
)
def test_bad_configurations_raise(panda, q, message):
    with pytest.raises(ConfigurationError, match=message):
        panda.fk(q)


def test_a_joint_named_by_two_channels_is_refused(panda):
    """A model joint takes one channel's value (`to_model_configuration` gathers it)."""
    channels = list(panda.spec.channels)
    channels[1] = dataclasses.replace(channels[1], joints=channels[0].joints)
    with pytest.raises(RobotSpecError, match="named by two channels"):
        Robot(dataclasses.replace(panda.spec, channels=tuple(channels)))
    q = panda.spec.home
    np.testing.assert_array_equal(panda.to_model_configuration(q), panda.channel_jacobian_map() @ q)
