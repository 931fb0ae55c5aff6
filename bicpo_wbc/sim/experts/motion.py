"""Goals and the minimum-jerk motion toward them (m, rad, s).

A goal (`Goal`) holds one `ArmGoal` per arm: end-effector position, rotation and gripper opening.
Between goals the end effector follows a quintic (minimum-jerk) trajectory (`Motion`) in the 6D
error e = [p - p_goal; log(R R_goal^T)] (m, rad) (`pose_errors`), from the state at the handoff
(pose, and the velocity and acceleration of the previous plan there) to rest at the goal at the
stage's end time. The end time is fixed when the stage starts, so replanning from the same state
toward the same goal reproduces the same trajectory: replanning every s cycles is smooth, and
when an object moves the trajectory bends toward the new goal with continuous velocity. A
minimum-jerk move of length L in time D peaks at 1.875 L / D; durations follow from the
configured peak speeds (`bicpo_wbc.sim.experts.runtime.Expert`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

# ---------------------------------------------------------------------------------- frames


def rz(angle: float) -> np.ndarray:
    """Rotation (3, 3) about the world z axis by `angle` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(rotation: np.ndarray) -> float:
    """Yaw (rad) of a rotation's x axis in the xy plane."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """angle modulo period, in [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def closest_yaw(angle: float, reference: float, period: float) -> float:
    """The yaw congruent to `angle` modulo `period` closest to `reference`."""
    return reference + wrap(angle - reference, period)


# ---------------------------------------------------------------------------------- goals


@dataclass(frozen=True)
class ArmGoal:
    """Where one arm should be: end-effector position (3,) m, rotation (3, 3), gripper m."""

    position: np.ndarray
    rotation: np.ndarray
    gripper: float

    def moved(
        self, offset=(0.0, 0.0, 0.0), rotation: np.ndarray | None = None, gripper: float | None = None
    ) -> ArmGoal:
        """This goal shifted by a world offset (3,), with another rotation or gripper opening."""
        return ArmGoal(
            self.position + np.asarray(offset, dtype=np.float64),
            self.rotation if rotation is None else rotation,
            self.gripper if gripper is None else float(gripper),
        )


#: One ArmGoal per arm, in the order of the robot's end effectors.
Goal = tuple[ArmGoal, ...]


# ---------------------------------------------------------------------------------- motion


#: heading(arm, position (3,)) -> yaw (rad): the frame about the vertical that rotations are
#: interpolated in (see `pose_errors`).
Heading = Callable[[int, np.ndarray], float]


def world_heading(arm: int, position: np.ndarray) -> float:
    """The world-fixed frame: heading 0 for every arm and position."""
    return 0.0


class Motion:
    """A quintic in the 6D error of every arm: from (e0, de0, dde0) at t0 to rest at 0 at t1.

    Args:
        goal: the goal the error is measured against.
        heading: the frame of the rotation error (see `pose_errors`).
        t0, t1: start and end times, s (t1 > t0).
        e0, de0, dde0: (n_arms, 6) error, its rate and its second derivative at t0.
    """

    def __init__(
        self, goal: Goal, heading: Heading, t0: float, t1: float, e0: np.ndarray, de0: np.ndarray, dde0: np.ndarray
    ):
        self.goal, self.heading, self.t0, self.t1 = goal, heading, t0, t1
        d = t1 - t0
        self._c = np.stack(
            [
                e0,
                de0,
                dde0 / 2,
                (-20 * e0 - 12 * de0 * d - 3 * dde0 * d**2) / (2 * d**3),
                (30 * e0 + 16 * de0 * d + 3 * dde0 * d**2) / (2 * d**4),
                (-12 * e0 - 6 * de0 * d - dde0 * d**2) / (2 * d**5),
            ]
        )  # (6, n_arms, 6): coefficients of s^0 .. s^5, s = t - t0

    def error(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(e, de, dde), each (n_arms, 6), at time t (rest at the goal after t1)."""
        if t >= self.t1:
            zero = np.zeros_like(self._c[0])
            return zero, zero, zero
        s = max(t - self.t0, 0.0)
        c = self._c
        e = c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5]))))
        de = c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))
        dde = 2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))
        return e, de, dde

    def poses(self, t: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per arm (position (3,), rotation (3, 3)) at time t (the inverse of `pose_errors`)."""
        e = self.error(t)[0]
        poses = []
        for a, g in enumerate(self.goal):
            p = g.position + e[a, :3]
            turn = rz(self.heading(a, p)) @ Rotation.from_rotvec(e[a, 3:]).as_matrix()
            poses.append((p, turn @ rz(-self.heading(a, g.position)) @ g.rotation))
        return poses


def pose_errors(poses: list[tuple[np.ndarray, np.ndarray]], goal: Goal, heading: Heading) -> np.ndarray:
    """(n_arms, 6) error of poses (position p, rotation R) against a goal (p_g, R_g):
    [p - p_g; log(Rz(-h(p)) R R_g^T Rz(h(p_g)))], h = heading(arm, .): rotations are compared in
    a frame that turns about the vertical with the heading (world-fixed when h = 0)."""
    errors = []
    for a, ((p, r), g) in enumerate(zip(poses, goal)):
        relative = rz(-heading(a, p)) @ r @ g.rotation.T @ rz(heading(a, g.position))
        errors.append(np.concatenate([p - g.position, Rotation.from_matrix(relative).as_rotvec()]))
    return np.array(errors)
