"""mink IK/QP: a task-space chunk (H, d_a) -> joint targets (H, n) that are always safe to send.

The chunk's layout and rotation encoding are `controllers.task_space`'s; the collision rows are
`controllers.collision_limit.ActiveCollisionLimit`'s.

`ChunkIK.solve` maps a chunk waypoint by waypoint from a seed configuration (the executor passes
the rolled handoff state q_{r+k} and the last outgoing command u_{r+k-1}; `ChunkIK.handoff_seed`
picks one by `IKConfig.seed`). Each waypoint takes up to `IKConfig.iterations` iterations of
differential IK with mink: a `FrameTask` per end effector, a `PostureTask` toward home (or the
previous target), Levenberg-Marquardt damping; limits: the waypoint box, that is the position
limits intersected with the velocity bound |q - q_prev| <= v_max T, and mink's collision
avoidance on the checked pairs that the robot's spec declares (`[[collision]]` in its robot.toml:
Panda: links, hand and fingers against the table and against each other; ALOHA: arm against
arm, each against the table and against itself). `ChunkIK.project` is the
joint-space mode: a posture task toward the requested joints, the same limits, so both action
spaces pass through one safety layer. After each QP the arm is clamped into the box; after the
waypoint its target is verified with `mj_geomDistance`, and a waypoint that comes closer than the
minimum distance (or whose QP failed) holds the previous target. A `SafetyReport` per waypoint
says how well it went; a waypoint whose residual stays above tolerance is infeasible, and a chunk
with an infeasible waypoint is invalid.

Gripper channels do not go through the QP: the requested opening is clamped to the channel's
limits and rate limited to v_max T, and the fingers are placed there before the arm is solved,
so that collision avoidance sees the fingers where they will be. The gripper never makes a
waypoint infeasible (it sets `Clamp.GRIPPER` instead).

The QP of one iteration is assembled from the mink tasks' weighted residuals and the collision
limit's rows, over the arm dofs only (the fingers are held: their columns are dropped), with the
waypoint box as bounds on the displacement dq (lower - q <= dq <= upper - q, so the waypoint's
iterations together stay in the box). Its variable is the displacement, so limits are evaluated
with dt = 1 s (mink's `CollisionAvoidanceLimit` divides its bound by dt). With
`IKConfig.stream_acceleration` the box of the arm joints is also held within c a_max T^2 of
the previous step, so that the stream of targets stays one the servo can follow. mink's `VelocityLimit`
is not used: it caps each iteration at v_max dt, not the waypoint. daqp is called directly (it
takes the box as simple bounds); osqp through qpsolvers.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Callable, Literal

import daqp
import mink
import mujoco
import numpy as np
import qpsolvers
import scipy.sparse

from controllers.collision_limit import ActiveCollisionLimit
from controllers.errors import real_array
from controllers.safety import (
    Clamp,
    IKConfigError,
    InvalidChunkError,
    InvalidSeedError,
    NonFiniteInputError,
    SafetyReport,
    collision_model,
    resolve_groups,
)
from controllers.task_space import rotation_angle, rotation_from_6d, task_space_layout
from controllers.timing import POSITION_SLACK
from robots.errors import RobotSpecError
from robots.model import Robot
from robots.spec import RobotSpec, TableSpec

#: Bound checks (position limit, velocity limit, box correction): rad or m, or relative.
_BOUND_TOLERANCE = 1e-6
#: Solver settings: OSQP's default tolerances (1e-3) would leave the box by up to 1e-3 rad.
_SOLVER_OPTIONS: dict[str, dict] = {
    "daqp": {},
    "osqp": {"eps_abs": 1e-6, "eps_rel": 1e-6, "max_iter": 20000, "raise_error": False},
}

# ---------------------------------------------------------------------------------- config


@functools.lru_cache(maxsize=8)
def _difference_rows(horizon: int) -> np.ndarray:
    """(2 (H - 1), H): the first differences x_h - x_{h-1}, then the second differences
    x_h - 2 x_{h-1} + x_{h-2} (for h = 1: x_1 - 2 x_0), of a path x (H,), h = 1..H-1."""
    first = np.eye(horizon)[1:] - np.eye(horizon, k=-1)[1:]
    second = first - np.eye(horizon, k=-1)[1:]
    second[1:] += np.eye(horizon, k=-2)[2:]
    return np.ascontiguousarray(np.vstack([first, second]))


@dataclass(frozen=True)
class IKConfig:
    """Parameters of `ChunkIK` (units: m, rad; costs are mink task costs).

    Attributes:
        solver: QP solver, "daqp" (default) or "osqp" (run with tolerances 1e-6; its polishing
            step prints to stdout, so it is off).
        iterations: most QP iterations per waypoint.
        position_tolerance: a waypoint whose end-effector position residual exceeds this is
            infeasible, m.
        orientation_tolerance: the same for the orientation residual, rad.
        joint_tolerance: joint mode: a waypoint whose joint residual exceeds this is infeasible.
        converged_position, converged_orientation, converged_joint: iteration stops once every
            residual is below these.
        min_step: iteration stops once an iteration moves no joint by more than this.
        position_cost, orientation_cost: frame task costs (per m, per rad).
        posture_cost: posture task cost in task mode (a regularizer).
        posture: posture target in task mode, "home" or "previous" (the previous waypoint).
        damping: Levenberg-Marquardt damping of every QP.
        min_distance: the distance every checked pair keeps in every returned target, m.
        collision_margin: the QP keeps min_distance + collision_margin, so that its linearized
            collision constraints rarely leave the verified minimum.
        detection_distance: pairs closer than this enter the QP's collision constraints; also the
            cap of the reported collision distance, m.
        collision_gain: mink's collision gain in (0, 1]: the fraction of the gap to the minimum
            that one iteration may close.
        reach: task mode: a target farther than this from the current end-effector position is
            pulled in along the same line for the QP (the residual is still measured against the
            request), m.
        seed: the state of the handoff a chunk is mapped from, where the caller gives both
            (`handoff_seed`, the mapper's `command`): "setpoint", the servo's setpoint q_{r+k};
            "command", the last outgoing command u_{r+k-1}, which the chunk continues. With
            "command" the first target keeps within v_max T of the previous command, as every
            later target does of its predecessor: the stream velocity the servo tracks stays
            within v_max. The setpoint lags the commands where the servo's acceleration limit
            binds (a velocity kink in the stream, which time synchronization spreads over every
            joint), and a box about a lagging setpoint refuses the chunk's continuation of the
            stream.
        stream_acceleration: with seed "command", a bound on how fast the stream of targets
            may change its velocity, as a fraction c of a_max T^2 per arm joint: consecutive steps
            (the first against the step u_{r+k-1} - u_{r+k-2} that reached the seed, the
            mapper's `previous`) differ by at most c a_max T^2. The servo's Ruckig trajectory
            reaches each target with the stream velocity (u_j - u_{j-1}) / T; from a tracked
            state (at u_{j-1}, with its stream velocity, at zero acceleration) it can meet the
            next target within one period T at |a| <= a_max only while the velocity changes by
            at most (sqrt(5) - 1) / 2 a_max T (bang-bang, jerk neglected), so c <= 0.6 keeps
            the setpoint within a fraction of a step of the commands. Where the position limits
            leave no step in that range (the stream heads into a limit faster than it can
            brake), the joint takes the step of its waypoint box closest to it. None (default):
            each step is bounded by v_max T alone.
    """

    solver: str = "daqp"
    iterations: int = 4
    position_tolerance: float = 2e-3
    orientation_tolerance: float = 1e-2
    joint_tolerance: float = 1e-3
    converged_position: float = 1e-4
    converged_orientation: float = 5e-4
    converged_joint: float = 1e-6
    min_step: float = 1e-5
    position_cost: float = 1.0
    orientation_cost: float = 0.5
    posture_cost: float = 1e-3
    posture: Literal["home", "previous"] = "home"
    damping: float = 1e-4
    min_distance: float = 0.01
    collision_margin: float = 0.005
    detection_distance: float = 0.1
    collision_gain: float = 0.5
    reach: float = 1.0
    seed: Literal["setpoint", "command"] = "setpoint"
    stream_acceleration: float | None = None

    def __post_init__(self):
        if self.solver not in _SOLVER_OPTIONS:
            raise IKConfigError(f"solver {self.solver!r} is not supported; use one of {sorted(_SOLVER_OPTIONS)}")
        if self.solver not in qpsolvers.available_solvers:
            raise IKConfigError(
                f"QP solver {self.solver!r} is not installed (available: {qpsolvers.available_solvers})"
            )
        if self.posture not in ("home", "previous"):
            raise IKConfigError(f"posture must be 'home' or 'previous', got {self.posture!r}")
        if self.seed not in ("setpoint", "command"):
            raise IKConfigError(f"seed must be 'setpoint' or 'command', got {self.seed!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise IKConfigError(f"iterations must be an integer >= 1, got {self.iterations!r}")
        positive = ("position_tolerance", "orientation_tolerance", "joint_tolerance", "converged_position",
                    "converged_orientation", "converged_joint", "min_step", "position_cost", "orientation_cost",
                    "reach")  # fmt: skip
        non_negative = ("posture_cost", "damping", "min_distance", "collision_margin")
        for name in positive + non_negative:
            value = getattr(self, name)
            if not (np.isfinite(value) and (value > 0 if name in positive else value >= 0)):
                raise IKConfigError(f"{name} must be finite and {'> 0' if name in positive else '>= 0'}, got {value}")
        if self.stream_acceleration is not None:
            if not (np.isfinite(self.stream_acceleration) and self.stream_acceleration > 0):
                raise IKConfigError(f"stream_acceleration must be finite and > 0, got {self.stream_acceleration}")
            if self.seed != "command":
                raise IKConfigError(
                    "stream_acceleration bounds the stream of commands, so it needs seed = 'command', "
                    f"got seed = {self.seed!r}"
                )
        if not 0 < self.collision_gain <= 1:
            raise IKConfigError(f"collision_gain must be in (0, 1], got {self.collision_gain}")
        if not self.detection_distance > self.min_distance + self.collision_margin:
            raise IKConfigError(
                f"detection_distance {self.detection_distance} must exceed min_distance + collision_margin "
                f"({self.min_distance + self.collision_margin})"
            )


    @classmethod
    def for_robot(cls, spec: RobotSpec, **overrides) -> "IKConfig":
        """The robot's own configuration: the defaults, then its robot.toml's `[ik]` fields, then
        `overrides`.

        Raises:
            IKConfigError: an `[ik]` entry or override that is no IKConfig field, or a bad value.
        """
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(spec.ik) - fields) + sorted(set(overrides) - fields)
        if unknown:
            raise IKConfigError(f"{spec.source}: [ik] or override names no IKConfig field: {unknown}")
        return cls(**{**spec.ik, **overrides})


@dataclass(frozen=True)
class ChunkResult:
    """Joint targets of one chunk and how each waypoint was mapped.

    Attributes:
        targets: (H, n) joint targets, finite, within the position limits, each within v_max T
            of the previous one (the first of the seed), every checked pair at least
            `IKConfig.min_distance` apart.
        reports: H SafetyReports, one per waypoint.
    """

    targets: np.ndarray
    reports: tuple[SafetyReport, ...]

    @property
    def valid(self) -> bool:
        """Every waypoint is feasible."""
        return all(report.feasible for report in self.reports)

    @property
    def infeasible(self) -> tuple[int, ...]:
        """Indices of the infeasible waypoints."""
        return tuple(h for h, report in enumerate(self.reports) if not report.feasible)


# ---------------------------------------------------------------------------------- the IK


@dataclass
class _Target:
    """What one waypoint asks for: end-effector poses (task mode) or joints (joint mode)."""

    gripper: np.ndarray  # (n_arms,) requested gripper commands
    poses: list[tuple[np.ndarray, np.ndarray, mink.SE3]] | None = None  # per arm: p (3,), R (3, 3), SE3
    joints: np.ndarray | None = None  # (n,) requested joints


class ChunkIK:
    """Maps task-space (or joint-space) chunks to safe joint targets for one robot.

    Holds its own MuJoCo model (the robot and the table) and mink configuration: not for
    concurrent use; make one per thread or process.

    Args:
        robot: the robot.
        config: IK parameters.
        table: the table the arms work at; by default the robot spec's own `[table]` (a scene
            passes its `Scene.table`, so that the IK checks the table the scene simulates).
    """

    def __init__(self, robot: Robot, config: IKConfig = IKConfig(), table: TableSpec | None = None):
        self.robot = robot
        self.spec = spec = robot.spec
        self.config = config
        self.layout = task_space_layout(spec)
        self.table = spec.table if table is None else table
        self.model = collision_model(robot, self.table)
        self.configuration = mink.Configuration(self.model)
        self._idx = robot.joint_indices(self.model)
        self._step = spec.velocity_max * spec.control_period  # (n,) v_max T
        # (n,) c a_max T^2, the largest change of step between targets (IKConfig.stream_acceleration)
        self._step_change = (
            None if config.stream_acceleration is None
            else config.stream_acceleration * spec.acceleration_max * spec.control_period**2
        )  # fmt: skip
        self._arm = np.array([c for arm in self.layout.arms for c in arm.arm_channels], dtype=np.intp)
        self._gripper = np.array([arm.gripper_channel for arm in self.layout.arms], dtype=np.intp)
        self._arm_dofs = self._idx.primary_dof[self._arm]
        self._no_rows = np.zeros((0, len(self._arm)))  # a QP without collision rows
        self._check_layout_against_model()

        self._frames = [self._frame(arm.frame) for arm in self.layout.arms]
        self._frame_tasks = [
            mink.FrameTask(name, kind, position_cost=config.position_cost, orientation_cost=config.orientation_cost)
            for kind, name, _ in self._frames
        ]
        self._posture_task = mink.PostureTask(self.model, cost=config.posture_cost)
        self._joint_task = mink.PostureTask(self.model, cost=1.0)
        self._home_qpos = self._qpos(spec.home)
        self._collision = ActiveCollisionLimit(
            self.model,
            resolve_groups(self.model, spec),
            gain=config.collision_gain,
            minimum_distance=config.min_distance + config.collision_margin,
            detection_distance=config.detection_distance,
        )
        #: The distance check every returned target passes (pairs: `checker.pairs`).
        self.checker = self._collision.checker
        self._request_data = mujoco.MjData(self.model)
        self._frames_now = self._frame_views(self.configuration.data)
        self._frames_requested = self._frame_views(self._request_data)

    # ------------------------------------------------------------------------------ set-up

    def _frame(self, frame: str) -> tuple[str, str, int]:
        """(mink frame type, name, id) of an end-effector frame: a site, else a body."""
        for kind, obj in (("site", mujoco.mjtObj.mjOBJ_SITE), ("body", mujoco.mjtObj.mjOBJ_BODY)):
            fid = mujoco.mj_name2id(self.model, obj, frame)
            if fid >= 0:
                return kind, frame, fid
        raise RobotSpecError(f"end-effector frame {frame!r} is neither a site nor a body of the MuJoCo model")

    def _check_layout_against_model(self) -> None:
        """Each end effector must move with its own arm's channels only, gripper excluded."""
        jacobians = self.robot.jacobians(self.spec.home)  # (n_ee, 6, n)
        for arm, jacobian in zip(self.layout.arms, jacobians):
            moving = set(np.flatnonzero(np.abs(jacobian).max(axis=0) > 1e-12).tolist())
            if not moving <= set(arm.arm_channels):
                raise RobotSpecError(
                    f"{self.spec.name}: end effector {arm.end_effector!r} moves with channels {sorted(moving)}, "
                    f"not only its arm block {list(arm.arm_channels)}"
                )

    def _qpos(self, q: np.ndarray) -> np.ndarray:
        """Channel vector (n,) -> model qpos (nq,) (mirrored fingers set)."""
        qpos = self.model.qpos0.copy()
        qpos[self._idx.qpos] = q[self._idx.channel]
        return qpos

    # ------------------------------------------------------------------------------ checks

    def check_seed(self, seed: np.ndarray) -> np.ndarray:
        """Return the seed as float64 (n,), or raise InvalidSeedError.

        The seed must be finite, inside the position limits (within `POSITION_SLACK`, then
        clipped onto them), and keep every checked pair at least `min_distance` apart.
        """
        return self._check_seed(seed)[0]

    def _check_seed(self, seed: np.ndarray) -> tuple[np.ndarray, float]:
        seed = real_array(seed, "seed", InvalidSeedError)
        spec = self.spec
        if seed.shape != (spec.n,):
            raise InvalidSeedError(f"seed has shape {seed.shape}, expected ({spec.n},) for {spec.name}")
        if not np.isfinite(seed).all():
            raise InvalidSeedError(f"seed is non-finite at channels {self._names(~np.isfinite(seed))}")
        outside = spec.outside_limits(seed, POSITION_SLACK)
        if outside.any():
            raise InvalidSeedError(f"seed outside the position limits: {spec.describe_outside(seed, outside)}")
        seed = np.clip(seed, spec.position_min, spec.position_max)
        distance = self.collision_distance(seed)
        if distance < self.config.min_distance:
            raise InvalidSeedError(
                f"seed brings a checked geom pair to {distance:.4g} m, closer than the minimum distance "
                f"{self.config.min_distance} m"
            )
        return seed, distance

    def handoff_seed(self, q: np.ndarray, command: np.ndarray | None) -> np.ndarray:
        """The seed (n,) a chunk that takes over at a handoff is mapped from: the setpoint
        q_{r+k} (n,), or with `IKConfig.seed` "command" the last outgoing command u_{r+k-1} (n,)
        where it is given (None: q). Either is checked as a seed by `solve` and `project`."""
        return q if self.config.seed == "setpoint" or command is None else command

    def handoff_step(self, command: np.ndarray | None, previous: np.ndarray | None) -> np.ndarray | None:
        """The step (n,) that reached the seed, u_{r+k-1} - u_{r+k-2}, which the first target
        continues under `IKConfig.stream_acceleration`; None without that bound or where either
        command is not given (the first target is then bounded by v_max T alone)."""
        if self._step_change is None or command is None or previous is None:
            return None
        step = np.asarray(command, dtype=np.float64) - np.asarray(previous, dtype=np.float64)
        if step.shape != (self.spec.n,) or not np.isfinite(step).all():
            raise InvalidSeedError(f"stream step u_{{r+k-1}} - u_{{r+k-2}} must be finite of shape ({self.spec.n},)")
        return step

    def collision_distance(self, q: np.ndarray) -> float:
        """Smallest distance over the checked pairs at channel configuration q (n,), m, capped at
        the detection distance (`mj_geomDistance` on this IK's model, table included)."""
        self.configuration.update(self._qpos(np.asarray(q, dtype=np.float64)))
        return self.checker.distance(self.configuration.data)

    def _names(self, mask: np.ndarray) -> list[str]:
        return [self.spec.channel_names[i] for i in np.flatnonzero(mask)]

    def _check_chunk(self, chunk: np.ndarray, width: int, what: str) -> np.ndarray:
        chunk = real_array(chunk, what, InvalidChunkError)
        if chunk.ndim != 2 or chunk.shape[1] != width or chunk.shape[0] == 0:
            raise InvalidChunkError(
                f"{what} has shape {chunk.shape}, expected (H, {width}) with H >= 1 for {self.spec.name}"
            )
        bad = ~np.isfinite(chunk)
        if bad.any():
            rows, cols = np.nonzero(bad)
            raise NonFiniteInputError(
                f"{what} has {int(bad.sum())} non-finite entries, first at waypoint {rows[0]}, column {cols[0]}"
            )
        return chunk

    # ------------------------------------------------------------------------------ mapping

    def solve(self, chunk: np.ndarray, seed: np.ndarray, stream_step: np.ndarray | None = None) -> ChunkResult:
        """Task mode: a task-space chunk (H, d_a) (layout: `self.layout`) -> ChunkResult.
        `stream_step` (n,): the step that reached the seed (`handoff_step`), which the first
        target continues under `IKConfig.stream_acceleration`.

        Raises:
            NonFiniteInputError: the chunk has NaN or inf entries.
            InvalidChunkError: wrong shape, or a degenerate 6D rotation.
            InvalidSeedError: see `check_seed`.
        """
        chunk = self._check_chunk(chunk, self.layout.dim, "task-space chunk")
        seed, distance = self._check_seed(seed)
        arms = self.layout.arms
        rotations = []  # per arm (H, 3, 3)
        for arm in arms:
            try:
                rotations.append(rotation_from_6d(chunk[:, arm.rotation]))
            except InvalidChunkError as exc:
                message = f"task-space chunk, arm {arm.end_effector!r}: {exc} (the index is the waypoint)"
                raise InvalidChunkError(message) from None
        quat = np.empty(4)
        targets = []
        for h, row in enumerate(chunk):
            poses = []
            for arm, rotation in zip(arms, rotations):
                mujoco.mju_mat2Quat(quat, rotation[h].ravel())
                position = row[arm.position]
                poses.append((position, rotation[h], mink.SE3(wxyz_xyz=np.concatenate([quat, position]))))
            targets.append(_Target(gripper=row[[arm.gripper.start for arm in arms]], poses=poses))
        return self._map(seed, distance, targets, stream_step)

    def project(self, joints: np.ndarray, seed: np.ndarray, stream_step: np.ndarray | None = None) -> ChunkResult:
        """Joint mode: requested joint targets (H, n) -> ChunkResult, each projected onto the safe
        set by the same QP (a posture task toward the request, the same limits); `stream_step`
        as in `solve`.

        Raises:
            NonFiniteInputError: the request has NaN or inf entries.
            InvalidChunkError: wrong shape.
            InvalidSeedError: see `check_seed`.
        """
        joints = self._check_chunk(joints, self.spec.n, "joint-space chunk")
        seed, distance = self._check_seed(seed)
        targets = [_Target(gripper=row[self._gripper], joints=row) for row in joints]
        return self._map(seed, distance, targets, stream_step)

    def mapper(
        self, space: Literal["task", "joint"] = "task", *, accept_infeasible: bool = False
    ) -> Callable[..., tuple[np.ndarray, bool]]:
        """The executor's ChunkMapper: (chunk, seed, command=None, previous=None) -> (targets
        (H, n), valid), the chunk mapped from `handoff_seed(seed, command)` continuing
        `handoff_step(command, previous)`: seed is q_{r+k}, command u_{r+k-1}, previous u_{r+k-2}.

        With `accept_infeasible`, a chunk counts as valid even where the IK could not track a
        waypoint within tolerance: its targets satisfy every safety invariant all the same (they
        are the closest safe approximation). A learned policy runs this way in closed loop, so
        that an approximate chunk still moves the robot instead of being dropped."""
        if space not in ("task", "joint"):
            raise IKConfigError(f"space must be 'task' or 'joint', got {space!r}")
        method = self.solve if space == "task" else self.project

        def map_chunk(
            chunk: np.ndarray, seed: np.ndarray, command: np.ndarray | None = None, previous: np.ndarray | None = None
        ) -> tuple[np.ndarray, bool]:
            result = method(chunk, self.handoff_seed(seed, command), self.handoff_step(command, previous))
            return result.targets, result.valid or accept_infeasible

        return map_chunk

    # ------------------------------------------------------------------------------ mapping a chunk

    def _map(
        self, seed: np.ndarray, distance: float, targets: list[_Target], stream_step: np.ndarray | None
    ) -> ChunkResult:
        joints = np.empty((len(targets), self.spec.n))
        reports = []
        previous = seed
        self.configuration.update(self._qpos(seed))
        for h, target in enumerate(targets):
            previous, distance, report = self._waypoint(previous, distance, target)
            joints[h] = previous
            reports.append(report)
        if self._step_change is not None:
            return self._stream_bounded(seed, stream_step, joints, targets, reports)
        return ChunkResult(targets=joints, reports=tuple(reports))

    # ------------------------------------------------------------------------------ stream bound

    def _stream_bounded(
        self,
        seed: np.ndarray,
        stream_step: np.ndarray | None,
        joints: np.ndarray,
        targets: list[_Target],
        reports: list[SafetyReport],
    ) -> ChunkResult:
        """The chunk's joint path (H, n) held to `IKConfig.stream_acceleration`: each arm joint
        whose path changes its step by more than c a_max T^2 is replaced by the closest path
        (least squares over the chunk) that does not, within v_max T per step and the position
        limits, continuing the stream step (`stream_step`, None: the first target is free in
        step change). Seeing the whole chunk, the path brakes before a waypoint it must stop
        at instead of overshooting it. A moved waypoint is verified and reported again
        (`Clamp.STREAM`); if one comes closer than the minimum distance, or a joint's bounded
        path does not exist (the stream heads into a position limit faster than it can brake),
        that part keeps the IK's own path."""
        bounded = joints.copy()
        for c in self._arm:
            path = self._bounded_joint_path(c, seed[c], None if stream_step is None else stream_step[c], joints[:, c])
            if path is not None:
                bounded[:, c] = path
        moved = np.flatnonzero(np.any(bounded != joints, axis=1))
        if moved.size == 0:
            return ChunkResult(targets=joints, reports=tuple(reports))
        bounded_reports = list(reports)
        for h in moved:
            distance = self.collision_distance(bounded[h])
            if distance < self.config.min_distance:
                return ChunkResult(targets=joints, reports=tuple(reports))
            previous, report = seed if h == 0 else bounded[h - 1], reports[h]
            bounded_reports[h] = self._report(
                bounded[h], previous, targets[h], report.iterations, distance, report.flags | Clamp.STREAM
            )
        return ChunkResult(targets=bounded, reports=tuple(bounded_reports))

    def _bounded_joint_path(
        self, channel: int, seed: float, stream_step: float | None, path: np.ndarray
    ) -> np.ndarray | None:
        """Channel `channel`'s path (H,) replaced by the closest one within the stream bound (a
        small QP: minimize ||x - path||^2 subject to |x_h - x_{h-1}| <= v_max T,
        |x_h - 2 x_{h-1} + x_{h-2}| <= c a_max T^2, the position limits; x_{-1} = seed,
        x_{-2} = seed - stream_step); None when `path` already keeps the bound or no such path
        exists."""
        change, step = self._step_change[channel], self._step[channel]
        steps = np.diff(path, prepend=seed)
        changes = np.diff(steps, prepend=steps[0] if stream_step is None else stream_step)
        if np.all(np.abs(changes) <= change * (1 + 1e-9)):
            return None
        horizon = len(path)
        lower = np.full(horizon, self.spec.position_min[channel])
        upper = np.full(horizon, self.spec.position_max[channel])
        lower[0], upper[0] = max(lower[0], seed - step), min(upper[0], seed + step)
        if stream_step is not None:
            lower[0], upper[0] = max(lower[0], seed + stream_step - change), min(upper[0], seed + stream_step + change)
        if lower[0] > upper[0]:
            return None
        rows = _difference_rows(horizon)
        m = horizon - 1
        row_upper = np.concatenate([np.full(m, step), np.full(m, change)])
        row_lower = -row_upper.copy()
        if m:  # x_1 - 2 x_0 + seed: the seed moves to the bounds
            row_upper[m] -= seed
            row_lower[m] -= seed
        x, _, exitflag, _ = daqp.solve(
            np.eye(horizon), -path, rows, np.concatenate([upper, row_upper]), np.concatenate([lower, row_lower]),
            np.zeros(horizon + 2 * m, dtype=np.intc),
        )  # fmt: skip
        if exitflag <= 0 or not np.isfinite(x).all():
            return None
        return np.clip(x, lower, upper)

    # ------------------------------------------------------------------------------ waypoints

    def _waypoint(self, previous: np.ndarray, previous_distance: float, target: _Target):
        """One waypoint from the previous target (n,), whose kinematics `self.configuration`
        holds. Returns (target (n,), its collision distance, SafetyReport)."""
        spec, config, arm = self.spec, self.config, self._arm
        flags = Clamp.NONE
        lower = np.maximum(spec.position_min, previous - self._step)
        upper = np.minimum(spec.position_max, previous + self._step)
        q = previous.copy()
        gripper = np.clip(target.gripper, lower[self._gripper], upper[self._gripper])
        if np.any(np.abs(gripper - target.gripper) > 1e-12):
            flags |= Clamp.GRIPPER
        q[self._gripper] = gripper
        qpos = self._qpos(q)
        configuration = self.configuration
        configuration.update(qpos)

        goal = None
        if target.poses is not None:
            tasks = self._set_frame_targets(target.poses)
            self._posture_task.set_target(self._home_qpos if config.posture == "home" else self._qpos(previous))
            tasks.append(self._posture_task)
        else:
            goal = np.clip(target.joints, lower, upper)  # the closest target in the box
            self._joint_task.set_target(self._qpos(goal))
            tasks = [self._joint_task]

        iterations = 0
        while iterations < config.iterations and not self._converged(q, target, goal):
            dq = self._solve_qp(tasks, lower[arm] - q[arm], upper[arm] - q[arm])
            if dq is None:
                flags |= Clamp.SOLVER_FAILURE
                break
            iterations += 1
            proposed = q[arm] + dq
            q[arm] = np.clip(proposed, lower[arm], upper[arm])
            if np.abs(q[arm] - proposed).max() > _BOUND_TOLERANCE:
                flags |= Clamp.CORRECTED
            qpos[self._idx.qpos] = q[self._idx.channel]
            configuration.update(qpos)
            if np.abs(dq).max() < config.min_step:
                break

        distance = self.checker.distance(configuration.data)
        if flags & Clamp.SOLVER_FAILURE or distance < config.min_distance:
            flags |= Clamp.HOLD
            q, distance = previous.copy(), previous_distance
            configuration.update(self._qpos(q))
        return q, distance, self._report(q, previous, target, iterations, distance, flags)

    def _set_frame_targets(self, poses) -> list:
        """Set each frame task's target; one farther than `reach` from the end effector is pulled
        in along the same line."""
        data = self.configuration.data
        for task, (kind, _, fid), (position, _, se3) in zip(self._frame_tasks, self._frames, poses):
            current = (data.site_xpos if kind == "site" else data.xpos)[fid]
            offset = position - current
            length = math.hypot(*offset.tolist())  # no overflow for huge finite targets
            if length > self.config.reach:
                pulled = current + offset * (self.config.reach / length)
                se3 = mink.SE3(wxyz_xyz=np.concatenate([se3.wxyz_xyz[:4], pulled]))
            task.set_target(se3)
        return list(self._frame_tasks)

    def _solve_qp(self, tasks: list, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
        """One iteration's displacement of the arm dofs, or None when the solver fails.

        minimize 1/2 dq^T H dq + c^T dq, H = W^T W + damping I, c = -W^T e, with the mink tasks'
        weighted residuals (W, e), subject to lower <= dq <= upper (the waypoint box) and the
        collision rows G dq <= h. The finger dofs are held, so only the arm dofs' columns enter.
        """
        configuration, a = self.configuration, self._arm_dofs
        weighted, errors, mu = [], [], self.config.damping
        for task in tasks:
            w, e, task_mu = task.compute_qp_residual(configuration)
            weighted.append(w)
            errors.append(e)
            mu += task_mu
        w = np.concatenate(weighted, axis=0)[:, a]
        hessian = w.T @ w
        hessian.flat[:: len(a) + 1] += mu
        gradient = -(np.concatenate(errors) @ w)
        collision = self._collision.compute_qp_inequalities(configuration, 1.0)
        if self.config.solver == "daqp":
            if collision.inactive:
                G, bupper, blower = self._no_rows, upper, lower
            else:
                G = collision.G[:, a]
                bupper = np.concatenate([upper, collision.h])
                blower = np.concatenate([lower, np.full(len(collision.h), -1e30)])
            dq, _, exitflag, _ = daqp.solve(hessian, gradient, G, bupper, blower, np.zeros(len(bupper), dtype=np.intc))
            found = exitflag > 0
        else:
            G = None if collision.inactive else scipy.sparse.csc_matrix(collision.G[:, a])
            dq = qpsolvers.solve_qp(
                scipy.sparse.csc_matrix(hessian), gradient, G, None if G is None else collision.h,
                lb=lower, ub=upper, solver="osqp", **_SOLVER_OPTIONS["osqp"],
            )  # fmt: skip
            found = dq is not None
        if not found or not np.isfinite(dq).all():
            return None
        return np.asarray(dq)

    # ------------------------------------------------------------------------------ residuals

    def _frame_views(self, data: mujoco.MjData) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per arm, views (3,) and (3, 3) of the end-effector frame's position and rotation in
        `data` (views into MjData's arrays: they follow every kinematics update)."""
        views = []
        for kind, _, fid in self._frames:
            xpos, xmat = (data.site_xpos, data.site_xmat) if kind == "site" else (data.xpos, data.xmat)
            views.append((xpos[fid], xmat[fid].reshape(3, 3)))
        return views

    def _pose_residuals(self, frames, poses) -> tuple[float, float]:
        """Largest position (m) and orientation (rad) error of `frames` against `poses`."""
        position = orientation = 0.0
        for (p, r), (p_target, r_target, *_) in zip(frames, poses):
            position = max(position, math.hypot(*(p - p_target).tolist()))  # no overflow
            orientation = max(orientation, rotation_angle(r_target, r))
        return position, orientation

    def _converged(self, q: np.ndarray, target: _Target, goal: np.ndarray | None) -> bool:
        """Task mode: the residuals are below the convergence thresholds. Joint mode: the arm is
        at `goal`, the request clipped into the waypoint's box."""
        config = self.config
        if target.poses is not None:
            position, orientation = self._pose_residuals(self._frames_now, target.poses)
            return position <= config.converged_position and orientation <= config.converged_orientation
        return float(np.abs(q[self._arm] - goal[self._arm]).max()) <= config.converged_joint

    def _requested_poses(self, joints: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """End-effector poses of requested joints (outside the limits too: MuJoCo FK)."""
        self._request_data.qpos[:] = self._qpos(joints)
        mujoco.mj_kinematics(self.model, self._request_data)
        return self._frames_requested

    def _report(self, q, previous, target: _Target, iterations: int, distance: float, flags: Clamp) -> SafetyReport:
        spec, config, arm = self.spec, self.config, self._arm
        if target.poses is not None:
            joint_residual = None
            position, orientation = self._pose_residuals(self._frames_now, target.poses)
            feasible = position <= config.position_tolerance and orientation <= config.orientation_tolerance
        else:
            joint_residual = float(np.abs(q[arm] - target.joints[arm]).max())
            position, orientation = self._pose_residuals(self._frames_now, self._requested_poses(target.joints))
            feasible = joint_residual <= config.joint_tolerance
        limit_distance = float(np.minimum(q[arm] - spec.position_min[arm], spec.position_max[arm] - q[arm]).min())
        step_ratio = float(min(1.0, (np.abs(q - previous) / self._step).max()))
        if limit_distance <= _BOUND_TOLERANCE:
            flags |= Clamp.POSITION_LIMIT
        if step_ratio >= 1.0 - _BOUND_TOLERANCE:
            flags |= Clamp.VELOCITY_LIMIT
        if distance < config.detection_distance:
            flags |= Clamp.COLLISION
        return SafetyReport(
            feasible=bool(feasible),
            position_residual=position,
            orientation_residual=orientation,
            joint_residual=joint_residual,
            iterations=iterations,
            limit_distance=limit_distance,
            step_ratio=step_ratio,
            collision_distance=float(distance),
            flags=flags,
        )
