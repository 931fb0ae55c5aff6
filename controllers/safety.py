"""The checks every joint command of the IK layer passes, and the report it gives per waypoint.

Three invariants hold for every joint target that `controllers.ik.ChunkIK` returns, whatever its
input (the tests check them with MuJoCo's own distance computation, not through the QP):

1. finite and inside the position limits;
2. within one control period's travel of the previous target (and of the seed):
   |q_i - q_{i-1}| <= v_max T per channel;
3. no checked geom pair closer than the minimum distance (`mujoco.mj_geomDistance`).

This module holds what those checks need: the IK's own MuJoCo model of the work cell
(`collision_model`, built by the robot from its spec's table, as the simulated scene is), the
checked geom pairs the robot's spec declares (`resolve_groups`; table, other arm and self
collisions), the distance check (`CollisionChecker`), the report (`SafetyReport`, `Clamp`),
the exceptions, and for the servo's Ruckig trajectories (Ruckig's free edition ignores position
limits, and its `Trajectory.position_extrema` can miss an overshoot) the exact position range
`trajectory_position_range` and the guard `check_plan_within_limits`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np

from controllers.errors import ControllerError, TrajectoryError
from controllers.extrema import trajectory_position_range
from controllers.timing import POSITION_SLACK, CyclePlan
from robots.model import Robot
from robots.spec import RobotSpec, TableSpec

# ---------------------------------------------------------------------------------- exceptions


class InvalidChunkError(ControllerError, ValueError):
    """A chunk of the wrong shape, or whose orientation columns are degenerate. No targets."""


class NonFiniteInputError(InvalidChunkError):
    """A chunk with NaN or inf entries. No targets are produced from it."""


class InvalidSeedError(ControllerError, ValueError):
    """A seed configuration of the wrong shape, non-finite, outside the position limits, or
    closer than the minimum distance on a checked pair."""


class IKConfigError(ControllerError, ValueError):
    """An IK parameter out of its valid range, or collision groups that do not fit the model."""


# ---------------------------------------------------------------------------------- checked pairs


def collision_model(robot: Robot, table: TableSpec | None = None) -> mujoco.MjModel:
    """The robot's work-cell model (`Robot.workcell_spec`: the robot and its table, by default the
    spec's own), compiled: the model the IK solves and verifies on."""
    return robot.workcell_spec(table).compile()


def resolve_groups(model: mujoco.MjModel, spec: RobotSpec) -> list[tuple[list[int], list[int]]]:
    """The spec's collision groups (`RobotSpec.collision_groups`, from its robot.toml) as geom ids
    of `model` (mink's collision-pair format).

    Raises:
        IKConfigError: the spec declares no collision groups, or an entry names no geom or body
            of the model.
    """
    if not spec.collision_groups:
        raise IKConfigError(f"{spec.source}: no [[collision]] groups declared for robot {spec.name!r}")

    def geoms(group: str, names: Sequence[str]) -> list[int]:
        ids: list[int] = []
        for name in names:
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
            if gid >= 0:
                ids.append(gid)
                continue
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if bid < 0:
                raise IKConfigError(f"collision group {group!r}: {name!r} is neither a geom nor a body of the model")
            body = [
                g
                for g in range(model.ngeom)
                if model.geom_bodyid[g] == bid and (model.geom_contype[g] or model.geom_conaffinity[g])
            ]
            if not body:
                raise IKConfigError(f"collision group {group!r}: body {name!r} has no collision geom")
            ids.extend(body)
        return ids

    return [(geoms(g.name, g.first), geoms(g.name, g.second)) for g in spec.collision_groups]


class CollisionChecker:
    """The smallest distance over a fixed set of geom pairs, by `mujoco.mj_geomDistance`.

    Before the exact distance, each pair gets a cheap lower bound: where one geom is a box fixed
    in the world (the table), the gap between that box and the other geom's bounding sphere
    (`geom_rbound` about `geom_xpos`); otherwise the gap between the two bounding spheres.
    Pairs whose bound exceeds the distance of interest cannot be closer and are not computed.
    Distances beyond `cap` are reported as `cap`.

    Args:
        model: the compiled model that holds the geoms.
        pairs: (geom id, geom id) pairs to check, in the order of `pair_distances`.
        cap: the largest distance reported, m (> 0).
    """

    def __init__(self, model: mujoco.MjModel, pairs: Sequence[tuple[int, int]], cap: float):
        if not cap > 0:
            raise IKConfigError(f"distance cap {cap} must be > 0")
        self.model = model
        self.pairs = tuple((int(a), int(b)) for a, b in pairs)
        self.cap = float(cap)
        ids = np.array(self.pairs, dtype=np.intp).reshape(-1, 2)
        g1, g2 = ids[:, 0], ids[:, 1]
        # Boxes welded to the world have a fixed pose: read it once from the model's kinematics.
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        static_box = (model.geom_type == mujoco.mjtGeom.mjGEOM_BOX) & (model.body_weldid[model.geom_bodyid] == 0)
        # Pairs with a static box are bounded by the box against the other geom's sphere
        # (per box: its center, rotation, half sizes, and the pair indices and other geoms).
        self._boxes = []
        with_box = static_box[g1] | static_box[g2]
        for box in np.unique(np.concatenate([g1[static_box[g1]], g2[static_box[g2]]])):
            index = np.flatnonzero((g1 == box) | (g2 == box))
            other = np.where(g1[index] == box, g2[index], g1[index])
            self._boxes.append(
                (index, other, data.geom_xpos[box].copy(), data.geom_xmat[box].reshape(3, 3).copy(),
                 model.geom_size[box].copy(), model.geom_rbound[other])
            )  # fmt: skip
        # The others by their bounding spheres.
        self._sphere_pairs = np.flatnonzero(~with_box)
        self._s1, self._s2 = g1[self._sphere_pairs], g2[self._sphere_pairs]
        self._radii = model.geom_rbound[self._s1] + model.geom_rbound[self._s2]
        self._fromto = np.empty(6)
        self._cached_qpos = b""
        self._cached_bounds = np.zeros(len(self.pairs))

    def lower_bounds(self, data: mujoco.MjData) -> np.ndarray:
        """A lower bound (P,) on each pair's distance where the geoms are apart, not positive where
        they penetrate (a bound on max(distance, 0)), m, from the current kinematics.

        Kept for the last configuration seen (`data.qpos`), which the kinematics must match.
        """
        key = data.qpos.tobytes()
        if key == self._cached_qpos:
            return self._cached_bounds
        xpos = data.geom_xpos
        bound = np.empty(len(self.pairs))
        if self._sphere_pairs.size:
            gap = xpos[self._s1] - xpos[self._s2]
            bound[self._sphere_pairs] = np.sqrt(np.einsum("ij,ij->i", gap, gap)) - self._radii
        for index, other, center, rotation, size, radius in self._boxes:
            local = np.abs((xpos[other] - center) @ rotation)  # in the box frame
            outside = np.maximum(local - size, 0.0)
            bound[index] = np.sqrt(np.einsum("ij,ij->i", outside, outside)) - radius
        self._cached_qpos, self._cached_bounds = key, bound
        return bound

    def near(self, data: mujoco.MjData, distance: float) -> np.ndarray:
        """Indices of the pairs that may be closer than `distance` (their lower bound is not above it)."""
        return np.flatnonzero(self.lower_bounds(data) <= distance)

    def pair_distances(self, data: mujoco.MjData) -> np.ndarray:
        """Distance of each pair (P,), m, capped at `cap`; negative when penetrating.

        `data` must hold current kinematics (mj_kinematics) for the configuration to check.
        """
        out = np.full(len(self.pairs), self.cap)
        model, fromto, cap = self.model, self._fromto, self.cap
        for p in self.near(data, cap).tolist():
            g1, g2 = self.pairs[p]
            out[p] = min(cap, mujoco.mj_geomDistance(model, data, g1, g2, cap, fromto))
        return out

    def distance(self, data: mujoco.MjData) -> float:
        """The smallest pair distance, m, capped at `cap` (`cap` when there are no pairs); the
        same number as the minimum of `pair_distances`.

        Pairs are computed in the order of their lower bounds, and the search stops at the first
        pair whose bound is positive and not below the smallest distance found: no later pair can
        come closer (a positive bound is a lower bound of the distance itself)."""
        bounds = self.lower_bounds(data)
        model, fromto = self.model, self._fromto
        best = self.cap
        for p in np.argsort(bounds, kind="stable").tolist():
            bound = bounds[p]
            if bound > 0.0 and bound >= best:
                break
            g1, g2 = self.pairs[p]
            best = min(best, mujoco.mj_geomDistance(model, data, g1, g2, self.cap, fromto))
        return float(best)


# ---------------------------------------------------------------------------------- the report


class Clamp(enum.IntFlag):
    """What limited or changed a waypoint's target (flags combine)."""

    NONE = 0
    #: An arm channel's target sits at a position limit (within 1e-6 rad or m).
    POSITION_LIMIT = enum.auto()
    #: A channel's step from the previous target is at v_max T (within 1e-6 relative).
    VELOCITY_LIMIT = enum.auto()
    #: A checked pair is within the collision detection distance: collision avoidance was active.
    COLLISION = enum.auto()
    #: The gripper request was clamped to its limits or rate limited to v_max T.
    GRIPPER = enum.auto()
    #: The QP's solution left the waypoint's position and velocity box by more than 1e-6 and was
    #: clamped back into it.
    CORRECTED = enum.auto()
    #: The waypoint holds the previous target: the solution came closer than the minimum
    #: distance on a checked pair, or the QP solver failed.
    HOLD = enum.auto()
    #: The QP solver returned no solution (the waypoint holds).
    SOLVER_FAILURE = enum.auto()
    #: The stream bound (IKConfig.stream_acceleration) moved the waypoint's arm target off the IK's
    #: own path (the report is the moved target's).
    STREAM = enum.auto()


@dataclass(frozen=True)
class SafetyReport:
    """How one waypoint was mapped.

    Attributes:
        feasible: the residuals are within the IK's tolerances (joint mode: the joint residual).
        position_residual: largest end-effector position error over the arms, m. Task mode:
            against the requested pose; joint mode: against the pose of the requested joints.
        orientation_residual: largest end-effector rotation error over the arms, rad (angle of
            R_target^T R).
        joint_residual: joint mode only (None in task mode): largest |q - q_requested| over the
            arm channels, rad or m.
        iterations: QP iterations spent on the waypoint.
        limit_distance: smallest distance of an arm channel to its nearest position limit, rad or m.
        step_ratio: largest |q_i - q_{i-1}| / (v_max T) over all channels, in [0, 1].
        collision_distance: smallest distance over the checked geom pairs, m, capped at the
            collision detection distance.
        flags: what limited or changed the target (`Clamp`).
    """

    feasible: bool
    position_residual: float
    orientation_residual: float
    joint_residual: float | None
    iterations: int
    limit_distance: float
    step_ratio: float
    collision_distance: float
    flags: Clamp


# ---------------------------------------------------------------------------------- the servo


def check_plan_within_limits(plan: CyclePlan, spec: RobotSpec) -> None:
    """Raise TrajectoryError unless the cycle's Ruckig trajectory stays within the position
    limits over its whole duration (`trajectory_position_range`, with `POSITION_SLACK`).

    Ruckig's free edition ignores `max_position` and may overshoot a target near a limit.
    `JointTiming.plan` already refuses such plans (it uses the same exact range where a plan
    comes near a limit); this is the independent check of any plan, e.g. one built elsewhere.
    """
    low, high = trajectory_position_range(plan.trajectory)
    outside = (low < spec.position_min - POSITION_SLACK) | (high > spec.position_max + POSITION_SLACK)
    if outside.any():
        detail = "; ".join(
            f"{spec.channel_names[i]} spans [{low[i]:.9g}, {high[i]:.9g}], limits [{spec.position_min[i]:.9g}, "
            f"{spec.position_max[i]:.9g}]"
            for i in np.flatnonzero(outside)
        )
        raise TrajectoryError(f"trajectory outside the position limits: {detail}")
