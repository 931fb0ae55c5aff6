"""The task-space action representation: where each arm's numbers sit in a chunk (H, d_a), the
6D rotation encoding, and the chunk that joint configurations reach.

Task-space action layout (`task_space_layout`): 10 numbers per arm, arms in the order of the
robot's end effectors,

    [x, y, z,  r11, r21, r31,  r12, r22, r32,  g]

position of the end-effector frame in the world frame (m); the first two columns of its world
rotation matrix (the continuous "6D" rotation representation; `rotation_from_6d` recovers R by
Gram-Schmidt, so the columns need not be unit or orthogonal); the gripper command in its channel's
units (m of travel per finger). Panda: d_a = 10 (end effector "tcp"); ALOHA: d_a = 20, the
left arm (columns 0-9) then the right arm (10-19).

This module does not import mink: a policy adapter or a data pipeline can encode and decode
task-space chunks without the IK's solver stack (`controllers.ik.ChunkIK` maps them to joints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.safety import InvalidChunkError, NonFiniteInputError
from robots.errors import RobotSpecError
from robots.model import Robot
from robots.spec import RobotSpec

#: Task-space numbers per arm: position (3), 6D rotation (6), gripper (1).
ARM_DIM = 10

# ---------------------------------------------------------------------------------- layout


@dataclass(frozen=True)
class ArmLayout:
    """One arm's columns of the task-space action and its command channels.

    Attributes:
        end_effector: the end effector's name in the RobotSpec.
        frame: the end-effector frame (a site or body of the model).
        offset: the arm's first column in the action vector.
        arm_channels: indices of the arm's joint channels (solved by the QP).
        gripper_channel: index of the arm's gripper channel.
    """

    end_effector: str
    frame: str
    offset: int
    arm_channels: tuple[int, ...]
    gripper_channel: int

    @property
    def position(self) -> slice:
        """Columns of the end-effector position (3), m, world frame."""
        return slice(self.offset, self.offset + 3)

    @property
    def rotation(self) -> slice:
        """Columns of the 6D rotation (6): the first, then the second column of R."""
        return slice(self.offset + 3, self.offset + 9)

    @property
    def gripper(self) -> slice:
        """Column of the gripper command (1), in the gripper channel's units."""
        return slice(self.offset + 9, self.offset + 10)


@dataclass(frozen=True)
class TaskSpaceLayout:
    """Where each arm lives in a task-space action vector of width `dim` = d_a."""

    robot: str
    arms: tuple[ArmLayout, ...]

    @property
    def dim(self) -> int:
        """d_a: 10 per arm."""
        return ARM_DIM * len(self.arms)

    def column_names(self) -> tuple[str, ...]:
        """Names of the d_a columns, e.g. 'left/x', 'left/r6_0', ..., 'left/gripper'."""
        per_arm = ("x", "y", "z", *(f"r6_{i}" for i in range(6)), "gripper")
        return tuple(f"{arm.end_effector}/{name}" for arm in self.arms for name in per_arm)


def _is_gripper(channel_name: str) -> bool:
    return channel_name == "gripper" or channel_name.endswith("/gripper")


def task_space_layout(spec: RobotSpec) -> TaskSpaceLayout:
    """The task-space action layout of a robot.

    The spec's channels must come in one block per end effector, in the order of
    `spec.end_effectors`, each block its arm joints followed by its gripper channel (named
    "gripper" or ".../gripper"). Panda: 7 joints + gripper, d_a = 10. ALOHA: left 6 + gripper,
    right 6 + gripper, d_a = 20.

    Raises:
        RobotSpecError: the channels do not split into such blocks.
    """
    grippers = [i for i, name in enumerate(spec.channel_names) if _is_gripper(name)]
    if len(grippers) != len(spec.end_effectors) or not grippers or grippers[-1] != spec.n - 1:
        raise RobotSpecError(
            f"{spec.name}: expected one gripper channel closing each of {len(spec.end_effectors)} arm blocks, "
            f"found gripper channels at {grippers} of {spec.n}"
        )
    arms, start = [], 0
    for a, (ee, gripper) in enumerate(zip(spec.end_effectors, grippers)):
        if gripper == start:
            raise RobotSpecError(f"{spec.name}: end effector {ee.name!r} has no arm joints before its gripper")
        arms.append(ArmLayout(ee.name, ee.frame, ARM_DIM * a, tuple(range(start, gripper)), gripper))
        start = gripper + 1
    return TaskSpaceLayout(spec.name, tuple(arms))


# ---------------------------------------------------------------------------------- rotations


def rotation_to_6d(rotation: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> 6D representation (..., 6): column 1, then column 2."""
    rotation = np.asarray(rotation, dtype=np.float64)
    return np.concatenate([rotation[..., :, 0], rotation[..., :, 1]], axis=-1)


def rotation_from_6d(r6: np.ndarray) -> np.ndarray:
    """6D representation (..., 6) -> rotation matrices (..., 3, 3) by Gram-Schmidt.

    Column 1 is the first 3-vector normalized; column 2 the second made orthogonal to it and
    normalized; column 3 their cross product. Scale does not matter (each vector is scaled by
    its largest entry first, so huge finite values do not overflow).

    Raises:
        NonFiniteInputError: an entry is NaN or inf.
        InvalidChunkError: a vector is zero, or the two are parallel (within 1e-6 rad).
    """
    r6 = np.asarray(r6, dtype=np.float64)
    if r6.shape[-1:] != (6,):
        raise InvalidChunkError(f"6D rotations need a last axis of 6, got shape {r6.shape}")
    if not np.isfinite(r6).all():
        raise NonFiniteInputError(f"6D rotation has non-finite entries at {_where(~np.isfinite(r6).all(axis=-1))}")
    a1, a2 = r6[..., :3], r6[..., 3:]
    s1 = np.abs(a1).max(axis=-1, keepdims=True)
    s2 = np.abs(a2).max(axis=-1, keepdims=True)
    zero = (s1 == 0)[..., 0] | (s2 == 0)[..., 0]
    if zero.any():
        raise InvalidChunkError(f"6D rotation has a zero column vector at {_where(zero)}")
    a1, a2 = a1 / s1, a2 / s2
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    b2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    norm2 = np.linalg.norm(b2, axis=-1, keepdims=True)
    if (norm2 < 1e-6).any():
        raise InvalidChunkError(f"6D rotation has parallel column vectors at {_where(norm2[..., 0] < 1e-6)}")
    b2 = b2 / norm2
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def _where(mask: np.ndarray) -> str:
    """The first few indices where a boolean array is true, for error messages."""
    if mask.ndim == 0:
        return "the input"
    found = [tuple(int(i) for i in index) if len(index) > 1 else int(index[0]) for index in np.argwhere(mask)[:5]]
    return f"index {found[0]}" if len(found) == 1 else f"indices {found}"


def rotation_angle(r_target: np.ndarray, r: np.ndarray) -> float:
    """Angle (rad) of the rotation between two rotation matrices (3, 3): of R_target^T R."""
    (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = (r_target.T @ r).tolist()
    sin = 0.5 * math.sqrt((d21 - d12) ** 2 + (d02 - d20) ** 2 + (d10 - d01) ** 2)
    return math.atan2(sin, 0.5 * (d00 + d11 + d22 - 1.0))


def task_space_chunk(robot: Robot, joints: np.ndarray) -> np.ndarray:
    """Joint configurations (H, n) -> the task-space chunk (H, d_a) that they reach (Pinocchio FK).

    The inverse of `ChunkIK.solve` on reachable chunks; also what demonstrations store.
    """
    layout = task_space_layout(robot.spec)
    joints = np.atleast_2d(np.asarray(joints, dtype=np.float64))
    chunk = np.empty((joints.shape[0], layout.dim))
    for h, q in enumerate(joints):
        poses = robot.fk(q)
        for arm, pose in zip(layout.arms, poses):
            chunk[h, arm.position] = pose[:3, 3]
            chunk[h, arm.rotation] = rotation_to_6d(pose[:3, :3])
            chunk[h, arm.gripper] = q[arm.gripper_channel]
    return chunk
