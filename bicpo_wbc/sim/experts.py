"""Scripted experts: a task-space waypoint plan per instruction type, served as a chunk source.

An expert (`Expert`, built by `make_expert`) is a `ChunkSource` with alignment "handoff": at each
request it returns the task-space chunk (H, d_a) (layout of `controllers.task_space.task_space_layout`)
that starts at the handoff cycle r + k, sampled from its plan and replanned from the current
state: it reads the object poses from the scene at request time and starts from the rolled
handoff, the end-effector pose of the last outgoing command u_{r+k-1}
(`request.handoff.handoff.command`). That pose, not `request.handoff.ee_poses` (the setpoint at
r + k, which lags the command stream by up to a few mrad while a joint moves at 1 rad/s), is what
the new chunk continues: starting from the setpoint, a_0 would step back by that lag, a velocity
dip that the servo's acceleration limits turn into a growing lag. Map the chunks with
`ChunkIK(robot, IKConfig.for_robot(robot.spec)).mapper("task")`, seeded at q_{r+k}.

Plans. A plan is a list of stages (approach, grasp, lift, transport, place, release, retreat;
pushes: approach behind the block with closed fingers at block height, push, back off, retreat).
Each stage has a goal per arm (end-effector position, rotation, gripper opening), recomputed
from the scene at every request; optionally a gate, a condition on the physical state that must
hold before the next stage starts (the fingers have closed on the object and stopped), and a
requirement that must keep holding while the stage runs (the object is still held, and off the
table). When a requirement fails or a gate waits longer than `ExpertConfig.gate_timeout`, the
expert plans anew from the scene as it is (which arm, from where; stages for an object already
in hand are skipped, and so is an approach or a carry when the arm is in the column above the
grasp, push or placing pose already), at most `ExpertConfig.retries` times, then holds. A first
request starts the plan the same way, so an expert that takes over from another source
continues its descent.

Motion. Between goals the end effector follows a quintic (minimum-jerk) trajectory in the 6D
error e = [p - p_goal; log(R R_goal^T)] (m, rad), from the state at the handoff (pose, and the
velocity and acceleration of the previous plan there) to rest at the goal at the stage's end
time. The end time is fixed when the stage starts, so replanning from the same state toward the
same goal reproduces the same trajectory: replanning every s cycles is smooth, and when an
object moves the trajectory bends toward the new goal with continuous velocity. A minimum-jerk
move of length L in time D peaks at 1.875 L / D; durations follow from the configured peak
speeds. The gripper command ramps toward its goal at 95% of the channel's speed limit, which the
IK also enforces, slowing down before the goal. Gripper: open = the channel's maximum, closed =
its minimum (0 on the Panda, 0.002 m on ALOHA).

Chunk timing: entry j (j = 0..H-1) of the chunk for request r with delay k is the plan at time
(r + k + 1 + j) T, the target reached at the end of cycle r + k + j; the plan at (r + k) T is the
handoff pose. Times are s since the expert's first request (cycle 0 of its executor run).

Geometry (measured on the shipped models; see `HandGeometry`): grasps are "fingers down" with
the gripper's yaw that of the object modulo 90 degrees (a peg: its long axis across the
fingers), chosen closest to the arm's natural yaw. Panda grasps put the TCP 1 cm above the
block's center (the fingertips then clear the table by 2 cm; the IK keeps 1.5 cm). ALOHA's finger
capsules (13.7 mm radius) touch an object's side only 14 mm above their lowest point, so its
grasps need the fingers within a few mm of the table, and at a handover the two grippers' capsules
come within 2 mm of each other: ALOHA's own IK config (its robot.toml's `[ik]`, read by
`IKConfig.for_robot`) keeps 0.5 mm (2 mm in the QP) instead of 10 mm (15 mm), with more damping
at the straight-wrist singularity.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from bicpo_wbc.sim.errors import SimError
from bicpo_wbc.sim.predicates import LIFT_HEIGHT, PUSH_DISTANCE, height
from bicpo_wbc.sim.scenes import Scene
from bicpo_wbc.sim.tasks import Task
from controllers.task_space import rotation_to_6d, task_space_layout
from robots.model import mujoco_frame_pose


class ExpertError(SimError):
    """An instruction no expert handles, or an ExpertConfig value out of range."""


# ---------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class ExpertConfig:
    """Parameters of the scripted experts (m, rad, s).

    Attributes:
        chunk_length: H, waypoints per chunk (one per control cycle).
        speed: peak end-effector speed of free moves, m/s.
        fine_speed: peak speed near objects (descending to a grasp, placing, handing over), m/s.
        push_speed: peak speed while pushing, m/s.
        angular_speed: peak end-effector angular speed, rad/s.
        min_duration: shortest move, s.
        approach_height: height of the approach pose above a grasp or push pose, m.
        column_radius, column_angle: a (re)started plan skips its approach (carry) when the end
            effector is already in the column above the grasp or push (placing) pose: within
            column_radius (m) of its xy, at most approach_height (lift_height) above it, within
            column_angle (rad) of its rotation (see `Expert.in_column`).
        lift_height: how far a grasped object is lifted, and the clearance it is carried at
            above its resting height, m.
        place_drop: an object is released this far above its resting place, m.
        push_distance: how far a push moves the block, m (success needs PUSH_DISTANCE).
        push_clearance: gap between the closed fingers and the block before a push, m.
        next_to_distance: center distance of a block put next to another, m.
        dwell: hold after a gripper command reached its goal, s.
        settled_speed: the fingers count as closed once they move slower than this, m/s.
        gate_timeout: longest wait at a gate before the plan restarts, s.
        retries: restarts before the expert gives up and holds its pose.
    """

    chunk_length: int = 16
    speed: float = 0.25
    fine_speed: float = 0.12
    push_speed: float = 0.12
    angular_speed: float = 0.8
    min_duration: float = 0.3
    approach_height: float = 0.08
    column_radius: float = 0.015
    column_angle: float = 0.8
    lift_height: float = 0.1
    place_drop: float = 0.004
    push_distance: float = 0.105
    push_clearance: float = 0.012
    next_to_distance: float = 0.052
    dwell: float = 0.1
    settled_speed: float = 0.01
    gate_timeout: float = 2.0
    retries: int = 2

    def __post_init__(self):
        if self.chunk_length < 1:
            raise ExpertError(f"chunk_length must be >= 1, got {self.chunk_length}")
        positive = ("speed", "fine_speed", "push_speed", "angular_speed", "min_duration", "gate_timeout")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ExpertError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.push_distance <= PUSH_DISTANCE:
            raise ExpertError(f"push_distance {self.push_distance} m must exceed PUSH_DISTANCE {PUSH_DISTANCE} m")
        if self.lift_height <= LIFT_HEIGHT:
            raise ExpertError(f"lift_height {self.lift_height} m must exceed LIFT_HEIGHT {LIFT_HEIGHT} m")


@dataclass(frozen=True)
class HandGeometry:
    """Where a suite's grippers hold things (m; "down" is the fingers-down rotation at yaw 0).

    Attributes:
        down: (3, 3) end-effector rotation of a fingers-down grasp at yaw 0.
        grasp_height: the end-effector frame's height above a block's center in a grasp.
        peg_grasp_height: the same for a peg lying on the table.
        pusher: (2,) half extents of the closed fingertips along the frame's x and y axes.
        wrist: (low, high) fingers-down yaws the wrist reaches comfortably, relative to the
            azimuth of the end effector about the world z axis (the Panda's joint 7 turns the hand:
            yaw ~ q1 - (q7 - pi/4), q7 in [-2.90, 2.90], here with 0.4 rad margins); None: any.
        pitch_first: the 6-DoF arm's wrist cannot turn the gripper about the vertical near a
            straight wrist (forearm roll and wrist rotate aligned: a singularity, where the IK
            outruns the joint speed limits). So rotations are interpolated relative to the arm's
            heading (the azimuth of the end effector seen from its base), and a grasp first
            pitches fingers down at the natural yaw (`Expert.natural_yaw`), then turns about the
            vertical (and turns back before pitching up).
    """

    down: np.ndarray
    grasp_height: float
    peg_grasp_height: float = 0.0
    pusher: tuple[float, float] = (0.0, 0.0)
    wrist: tuple[float, float] | None = None
    pitch_first: bool = False


#: Panda: the TCP's z axis points along the fingers; fingertip pads 19 mm tall, 17.6 mm wide.
#: ALOHA: the gripper site's x axis points along the fingers, y across them.
GEOMETRY = {
    "panda": HandGeometry(
        down=np.diag([1.0, -1.0, -1.0]), grasp_height=0.01, pusher=(0.0088, 0.0152), wrist=(-1.71, 3.28)
    ),
    "aloha": HandGeometry(
        down=np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
        grasp_height=0.014,
        peg_grasp_height=0.012,
        pitch_first=True,
    ),
}


# ---------------------------------------------------------------------------------- geometry


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _yaw(rotation: np.ndarray) -> float:
    """Yaw (rad) of a rotation's x axis in the xy plane."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def _wrap(angle: float, period: float = 2 * np.pi) -> float:
    """angle modulo period, in [-period/2, period/2)."""
    return float((angle + period / 2) % period - period / 2)


def _closest_yaw(angle: float, reference: float, period: float) -> float:
    """The yaw congruent to `angle` modulo `period` closest to `reference`."""
    return reference + _wrap(angle - reference, period)


# ---------------------------------------------------------------------------------- goals, stages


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


@dataclass(frozen=True)
class Stage:
    """One step of a plan.

    Attributes:
        name: what it does, e.g. "descend".
        goal: entry -> goal: the stage's goal from the goal the plan had when it entered this
            stage (the previous stage's); reads object poses from the scene when called.
        gate: must hold (at a request after the stage's motion ended) before the next stage.
        requires: must hold at every request while the stage runs, else the plan restarts.
        speed: peak linear speed of its motion, m/s (default: ExpertConfig.speed).
        skip: when the plan starts (or restarts), its leading stages whose `skip` holds are
            skipped (a pick when the object is in hand already, an approach or a carry when the
            arm is above the grasp or the placing pose already).
    """

    name: str
    goal: Callable[[Goal], Goal]
    gate: Callable[[], bool] | None = None
    requires: Callable[[], bool] | None = None
    speed: float | None = None
    skip: Callable[[], bool] | None = None


#: heading(arm, position (3,)) -> yaw (rad): the frame about the vertical that rotations are
#: interpolated in (see `_errors`).
Heading = Callable[[int, np.ndarray], float]


def _world_heading(arm: int, position: np.ndarray) -> float:
    return 0.0


class _Motion:
    """A quintic in the 6D error of every arm: from (e0, de0, dde0) at t0 to rest at 0 at t1.

    Args:
        goal: the goal the error is measured against.
        heading: the frame of the rotation error (see `_errors`).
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
        """Per arm (position (3,), rotation (3, 3)) at time t (the inverse of `_errors`)."""
        e = self.error(t)[0]
        poses = []
        for a, g in enumerate(self.goal):
            p = g.position + e[a, :3]
            turn = _rz(self.heading(a, p)) @ Rotation.from_rotvec(e[a, 3:]).as_matrix()
            poses.append((p, turn @ _rz(-self.heading(a, g.position)) @ g.rotation))
        return poses


def _errors(poses: list[tuple[np.ndarray, np.ndarray]], goal: Goal, heading: Heading) -> np.ndarray:
    """(n_arms, 6) error of poses (position p, rotation R) against a goal (p_g, R_g):
    [p - p_g; log(Rz(-h(p)) R R_g^T Rz(h(p_g)))], h = heading(arm, .): rotations are compared in
    a frame that turns about the vertical with the heading (world-fixed when h = 0)."""
    errors = []
    for a, ((p, r), g) in enumerate(zip(poses, goal)):
        relative = _rz(-heading(a, p)) @ r @ g.rotation.T @ _rz(heading(a, g.position))
        errors.append(np.concatenate([p - g.position, Rotation.from_matrix(relative).as_rotvec()]))
    return np.array(errors)


@dataclass
class _Span:
    """A stage's place on the timeline: its goal and its motion's start and end, s."""

    index: int
    goal: Goal
    start: float
    end: float
    motion: _Motion | None = None


# ---------------------------------------------------------------------------------- the expert


class Expert:
    """A scripted expert for one instruction: a ChunkSource with alignment "handoff".

    Args:
        scene: the scene it acts in (it reads object poses and contacts at each request).
        task: the instruction.
        config: speeds, heights, timeouts.

    Raises:
        ExpertError: no expert for the task's type in this suite.
    """

    alignment = "handoff"

    def __init__(self, scene: Scene, task: Task, config: ExpertConfig = ExpertConfig()):
        if task.suite != scene.suite or task.kind not in _PLANNERS[scene.suite]:
            raise ExpertError(f"no expert for {task.kind!r} in the {scene.suite} suite (task suite {task.suite!r})")
        self.scene, self.task, self.config = scene, task, config
        self.robot = scene.robot
        spec = self.robot.spec
        self.layout = task_space_layout(spec)
        self.period = spec.control_period
        self.geometry = GEOMETRY[scene.suite]
        arms = range(len(self.layout.arms))
        self.grippers = tuple(next(g for g in scene.grippers if g.end_effector == a) for a in arms)
        channels = [g.channel for g in self.grippers]
        self.open = spec.position_max[channels]
        self.closed = spec.position_min[channels]
        self._gripper_speed = 0.95 * spec.velocity_max[channels]  # (n_arms,) m/s
        self._gripper_braking = 0.5 * spec.acceleration_max[channels]  # (n_arms,) m/s^2
        first_joints = [spec.channels[arm.arm_channels[0]].joints[0] for arm in self.layout.arms]
        #: (n_arms, 3) where each arm's first joint axis crosses the world (its base), m.
        self.bases = np.array([scene.data.xanchor[scene.model.joint(j).id] for j in first_joints])
        self.heading: Heading = self.natural_yaw if self.geometry.pitch_first else _world_heading
        self._planner = _PLANNERS[scene.suite][task.kind]
        self.stages: tuple[Stage, ...] = self._planner(self)
        self.retries = 0
        self.home: Goal | None = None  # the pose at the first request
        self._span: _Span | None = None
        self._plan: list[_Span] = []  # what the previous chunk was sampled from

    # ------------------------------------------------------------------------------ requests

    def __call__(self, request) -> np.ndarray:
        """The chunk (H, d_a) for a ChunkRequest (see the module docstring)."""
        tau = (request.cycle + request.delay) * self.period
        q = request.handoff.handoff.command  # u_{r+k-1}
        poses = [(pose[:3, 3].copy(), pose[:3, :3].copy()) for pose in self.robot.fk(q)]
        rates = self._rates(tau, poses, request.handoff.ee_velocities)
        if self.home is None:
            self.home = tuple(ArmGoal(p, r, float(q[g.channel])) for (p, r), g in zip(poses, self.grippers))
            self._span = self._enter(self._first_stage(), self.home, tau)
        self._advance(tau, poses)
        span = self._span
        span.goal = self.stages[span.index].goal(self._entry)
        e0 = _errors(poses, span.goal, self.heading)
        span.motion = _Motion(span.goal, self.heading, tau, max(span.end, tau + self.period), e0, *rates)
        plan = self._lookahead(span, tau + (self.config.chunk_length + 1) * self.period)
        self._plan = plan
        return self._sample(plan, tau, q)

    def _rates(self, tau: float, poses, velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(de, dde) (n_arms, 6) at the handoff: the previous plan's, if the handoff pose is on it;
        else the handoff's end-effector velocity and no acceleration."""
        for span in self._plan:
            if span.motion is not None and span.start <= tau < span.end:
                planned = span.motion.poses(tau)
                off = _errors(poses, tuple(ArmGoal(p, r, 0.0) for p, r in planned), _world_heading)
                if np.abs(off[:, :3]).max() < 2e-3 and np.abs(off[:, 3:]).max() < 2e-2:
                    return span.motion.error(tau)[1:]
                break
        return np.asarray(velocities, dtype=np.float64).reshape(-1, 6), np.zeros((len(poses), 6))

    def _enter(self, index: int, entry: Goal, start: float) -> _Span:
        """Start stage `index` at time `start` from the goal `entry` (the previous stage's)."""
        self._entry = entry
        goal = self.stages[index].goal(entry)
        return _Span(index, goal, start, start + self._duration(self.stages[index], entry, goal))

    def _duration(self, stage: Stage, start: Goal, goal: Goal) -> float:
        """Time for a stage's move from `start` to `goal` at its peak speeds, plus the dwell after a
        gripper move, s."""
        config = self.config
        speed = config.speed if stage.speed is None else stage.speed
        duration = config.min_duration
        for a, (s, g) in enumerate(zip(start, goal)):
            distance = float(np.linalg.norm(g.position - s.position))
            angle = float(np.linalg.norm(Rotation.from_matrix(g.rotation @ s.rotation.T).as_rotvec()))
            duration = max(duration, 1.875 * distance / speed, 1.875 * angle / config.angular_speed)
            if abs(g.gripper - s.gripper) > 1e-9:
                speed, braking = self._gripper_speed[a], self._gripper_braking[a]
                travel = abs(g.gripper - s.gripper) / speed + speed / (2 * braking)
                duration = max(duration, np.ceil(travel / self.period) * self.period + config.dwell)
        return duration

    def _advance(self, tau: float, poses) -> None:
        """Move on through the stages whose motion has ended and whose gate holds; restart when a
        requirement fails or a gate times out."""
        config = self.config
        while True:
            span = self._span
            stage = self.stages[span.index]
            if stage.requires is not None and not stage.requires():
                self._restart(tau, poses)
                return
            if span.index == len(self.stages) - 1 or tau < span.end:
                return
            if stage.gate is None:
                start = span.end
            elif stage.gate():
                start = tau
            else:
                if tau - span.end > config.gate_timeout:
                    self._restart(tau, poses)
                return
            self._span = self._enter(span.index + 1, span.goal, start)

    def _restart(self, tau: float, poses) -> None:
        """Start the plan again from where the arms are (or hold there once out of retries)."""
        here = tuple(ArmGoal(p, r, g.gripper) for (p, r), g in zip(poses, self._span.goal))
        if self.retries >= self.config.retries:
            self.stages = (Stage("give up", lambda entry: entry),)
        else:
            self.retries += 1
            self.stages = self._planner(self)  # from the scene as it is now (which arm, where)
        self._span = self._enter(self._first_stage(), here, tau)

    def _first_stage(self) -> int:
        """Where a (re)started plan begins: after its leading stages whose `skip` holds."""
        index = 0
        while index < len(self.stages) - 1 and self.stages[index].skip is not None and self.stages[index].skip():
            index += 1
        return index

    def _lookahead(self, span: _Span, horizon: float) -> list[_Span]:
        """The current span and the stages that follow it up to `horizon` (s) or to a gate."""
        plan = [span]
        while span.end < horizon and span.index < len(self.stages) - 1 and self.stages[span.index].gate is None:
            stage = self.stages[span.index + 1]
            goal = stage.goal(span.goal)
            end = span.end + self._duration(stage, span.goal, goal)
            zeros = np.zeros((len(goal), 6))
            e0 = _errors([(g.position, g.rotation) for g in span.goal], goal, self.heading)
            motion = _Motion(goal, self.heading, span.end, end, e0, zeros, zeros)
            span = _Span(span.index + 1, goal, span.end, end, motion)
            plan.append(span)
        return plan

    def _sample(self, plan: list[_Span], tau: float, q: np.ndarray) -> np.ndarray:
        """The chunk (H, d_a) sampled from the plan at (r + k + 1 + j) T."""
        chunk = np.empty((self.config.chunk_length, self.layout.dim))
        gripper = np.array([q[g.channel] for g in self.grippers])
        for j in range(self.config.chunk_length):
            t = tau + (j + 1) * self.period
            span = next((s for s in plan if t < s.end), plan[-1])
            gripper = self._ramp(gripper, np.array([g.gripper for g in span.goal]))
            for arm, (p, r), g in zip(self.layout.arms, span.motion.poses(t), gripper):
                chunk[j, arm.position] = p
                chunk[j, arm.rotation] = rotation_to_6d(r)
                chunk[j, arm.gripper] = g
        return chunk

    def _ramp(self, gripper: np.ndarray, target: np.ndarray) -> np.ndarray:
        """One cycle's gripper commands (n_arms,) toward the target: at most the ramp speed, and
        slowing down at half the acceleration limit before the target (a command that stops
        dead at the channel's limit makes the servo's trajectory overshoot it)."""
        remaining = target - gripper
        speed = np.minimum(self._gripper_speed, np.sqrt(2 * self._gripper_braking * np.abs(remaining)))
        return gripper + np.sign(remaining) * np.minimum(np.abs(remaining), speed * self.period)

    # ------------------------------------------------------------------------------ scene helpers

    def tcp(self, arm: int) -> np.ndarray:
        """Measured world pose (4, 4) of an arm's end-effector frame (MuJoCo, now)."""
        return mujoco_frame_pose(self.scene.model, self.scene.data, self.grippers[arm].frame)

    def held(self, name: str, arm: int) -> bool:
        """The arm's gripper holds the object (both fingers touch it)."""
        return self.scene.grasped(name, self.grippers[arm].spec.name)

    def carried(self, name: str, arm: int) -> bool:
        """The arm holds the object off the table (at least 2 cm above its resting height): a
        grip at an edge can drag an object along the table while both fingers touch it."""
        return self.held(name, arm) and height(self.scene, name) >= 0.02

    def in_column(self, arm: int, pose: ArmGoal, height: float, *, gripper: bool = True) -> bool:
        """The arm's measured end effector is in the column above `pose` (a grasp, push or
        placing pose): horizontally within `column_radius` of it, from 5 mm below it to 1 cm over
        `height` (m) above it, rotated within `column_angle` of it, and (`gripper`) its gripper
        measured within a quarter of the channel's range of the pose's opening. A plan that
        restarts there moves down from where the arm is instead of rising to the pose `height`
        above first: the correction episodes' expert then continues a policy's descent as the
        demonstrations do."""
        config, tcp = self.config, self.tcp(arm)
        offset = tcp[:3, 3] - pose.position
        above = -0.005 <= offset[2] <= height + 0.01
        turn = float(np.linalg.norm(Rotation.from_matrix(tcp[:3, :3] @ pose.rotation.T).as_rotvec()))
        channel = self.grippers[arm].channel
        span = 0.25 * (self.open[arm] - self.closed[arm])
        opening = not gripper or abs(self.scene.servo.measured_q()[channel] - pose.gripper) <= span
        near = float(np.linalg.norm(offset[:2])) <= config.column_radius and turn <= config.column_angle
        return above and near and opening

    def measured(self) -> Goal:
        """Every arm's measured end-effector pose and gripper opening, as a goal."""
        q = self.scene.servo.measured_q()
        return tuple(
            ArmGoal(tcp[:3, 3].copy(), tcp[:3, :3].copy(), float(q[g.channel]))
            for tcp, g in ((self.tcp(a), g) for a, g in enumerate(self.grippers))
        )

    def closed_on(self, name: str, arm: int) -> Callable[[], bool]:
        """Gate: the arm's fingers hold the object and have stopped moving."""
        channel = self.grippers[arm].channel

        def gate() -> bool:
            settled = abs(self.scene.servo.measured_v()[channel]) < self.config.settled_speed
            return settled and self.held(name, arm)

        return gate

    def in_hand(self, name: str, arm: int) -> tuple[np.ndarray, np.ndarray]:
        """The object's position (3,) and rotation (3, 3) in the arm's end-effector frame."""
        tcp = self.tcp(arm)
        return tcp[:3, :3].T @ (self.scene.position(name) - tcp[:3, 3]), tcp[:3, :3].T @ self.scene.rotation(name)

    def object_yaw(self, name: str) -> float:
        """Yaw (rad) of an upright object's x axis."""
        return _yaw(self.scene.rotation(name))

    def down(self, yaw: float) -> np.ndarray:
        """The fingers-down rotation (3, 3) at a yaw."""
        return _rz(yaw) @ self.geometry.down

    def hand_yaw(self, rotation: np.ndarray) -> float:
        """The yaw psi of a fingers-down rotation down(psi) (3, 3)."""
        return _yaw(rotation @ self.geometry.down.T)

    def natural_yaw(self, arm: int, position: np.ndarray) -> float:
        """The fingers-down yaw at which the arm reaches `position` (3,) without turning its wrist
        about the vertical: the azimuth of the position seen from the arm's base (for both robots
        the home pose's heading is the azimuth of its end effector)."""
        offset = np.asarray(position)[:2] - self.bases[arm, :2]
        return float(np.arctan2(offset[1], offset[0]))

    def choose_yaw(self, angle: float, period: float, reference: float, position: np.ndarray) -> float:
        """The fingers-down yaw congruent to `angle` modulo `period` closest to `reference` among
        those the wrist reaches at `position` (3,) (`HandGeometry.wrist`)."""
        first = _closest_yaw(angle, reference, period)
        candidates = sorted((first + m * period for m in range(-3, 4)), key=lambda yaw: abs(yaw - reference))
        window = self.geometry.wrist
        if window is None:
            return candidates[0]
        azimuth = float(np.arctan2(position[1], position[0]))
        low, high = window
        inside = [yaw for yaw in candidates if low <= yaw - azimuth <= high]
        if inside:
            return inside[0]
        return min(candidates, key=lambda yaw: abs(yaw - azimuth - 0.5 * (low + high)))

    def grasp_yaw(self, name: str, arm: int) -> float:
        """The fingers-down yaw that grasps the object across a face: its yaw modulo 90 deg
        (a peg: modulo 180 deg, its long axis across the fingers), closest to the arm's natural yaw."""
        period = np.pi if self.scene.object(name).spec.category == "peg" else np.pi / 2
        position = self.scene.position(name)
        return self.choose_yaw(self.object_yaw(name), period, self.natural_yaw(arm, position), position)


# ---------------------------------------------------------------------------------- plans


def _set(goal: Goal, arm: int, target: ArmGoal) -> Goal:
    """The goal with one arm's target replaced."""
    return goal[:arm] + (target,) + goal[arm + 1 :]


def _pick_stages(
    expert: Expert, name: str, arm: int, grasp_height: float | None = None, toward_top: float = 0.0
) -> list[Stage]:
    """Approach above the object (gripper opening), descend, close (gate), lift.

    The grasp is `toward_top` (m) off the object's center along the fingers-down frame's z axis
    (ALOHA: the end of a peg that points up once the gripper turns horizontal)."""
    config, scene = expert.config, expert.scene
    height = expert.geometry.grasp_height if grasp_height is None else grasp_height

    def pose(above: float, yaw: Callable[[np.ndarray], float]) -> ArmGoal:
        center = scene.position(name)
        rotation = expert.down(yaw(center))
        position = np.array([center[0], center[1], scene.rest_height(name) + height + above])
        position[:2] += toward_top * rotation[:2, 2]
        return ArmGoal(position, rotation, expert.open[arm])

    def grasp(entry: Goal, above: float, yaw: Callable[[np.ndarray], float]) -> Goal:
        return _set(entry, arm, pose(above, yaw))

    aligned = lambda center: expert.grasp_yaw(name, arm)
    over = lambda: expert.in_column(arm, pose(0.0, aligned), config.approach_height)
    if expert.geometry.pitch_first:
        natural = lambda center: expert.natural_yaw(arm, center)
        approach = [
            Stage("approach", lambda entry: grasp(entry, config.approach_height, natural), skip=over),
            Stage("align", lambda entry: grasp(entry, config.approach_height, aligned), skip=over),
        ]
    else:
        approach = [Stage("approach", lambda entry: grasp(entry, config.approach_height, aligned), skip=over)]
    return [
        *approach,
        Stage("descend", lambda entry: grasp(entry, 0.0, aligned), speed=config.fine_speed),
        Stage(
            "grasp",
            lambda entry: _set(entry, arm, entry[arm].moved(gripper=expert.closed[arm])),
            gate=expert.closed_on(name, arm),
        ),
        Stage(
            "lift",
            lambda entry: _set(entry, arm, entry[arm].moved((0.0, 0.0, config.lift_height))),
            requires=lambda: expert.held(name, arm),
            speed=config.fine_speed,
        ),
    ]


def _pick(
    expert: Expert, name: str, arm: int, grasp_height: float | None = None, toward_top: float = 0.0
) -> list[Stage]:
    """`_pick_stages`, skipped at the plan's start when the arm already holds the object (its
    approach also when the arm is in the column above the grasp)."""
    held = lambda: expert.held(name, arm)

    def skip(stage: Stage) -> Callable[[], bool]:
        return held if stage.skip is None else lambda: held() or stage.skip()

    stages = _pick_stages(expert, name, arm, grasp_height, toward_top)
    return [Stage(s.name, s.goal, s.gate, s.requires, s.speed, skip=skip(s)) for s in stages]


def _carried(expert: Expert, name: str, arm: int, entry: Goal, center: np.ndarray, yaw: float) -> Goal:
    """The goal that puts the held object's center at `center` (3,), fingers down at hand yaw `yaw`."""
    local, _ = expert.in_hand(name, arm)
    rotation = expert.down(yaw)
    return _set(entry, arm, ArmGoal(center - rotation @ local, rotation, expert.closed[arm]))


def _keep_yaw(entry_yaw: float) -> float:
    return entry_yaw


def _place_stages(
    expert: Expert,
    name: str,
    arm: int,
    where: Callable[[], np.ndarray],
    hand_yaw: Callable[[float], float] = _keep_yaw,
) -> list[Stage]:
    """Carry the held object above `where()` (its resting center (3,)), lower it, release, retreat
    (the carry skipped at a plan's start when the arm holds the object in the column above its
    placing pose already).

    `hand_yaw` maps the hand's yaw at the stage's entry to the yaw it places at (a function of
    things that stay put while the object is carried, so that recomputing it is stable)."""
    config = expert.config
    held = lambda: expert.held(name, arm)
    carried = lambda: expert.carried(name, arm)

    def over(entry: Goal, above: float) -> Goal:
        yaw = hand_yaw(expert.hand_yaw(entry[arm].rotation))
        return _carried(expert, name, arm, entry, where() + (0.0, 0.0, above), yaw)

    # held and already in the column above the placing pose: lower from there
    lowering = lambda: held() and expert.in_column(arm, over(expert.measured(), config.place_drop)[arm],
                                                   config.lift_height, gripper=False)  # fmt: skip
    return [
        Stage("transport", lambda entry: over(entry, config.lift_height), requires=carried, skip=lowering),
        Stage("lower", lambda entry: over(entry, config.place_drop), requires=held, speed=config.fine_speed),
        Stage("release", lambda entry: _set(entry, arm, entry[arm].moved(gripper=expert.open[arm]))),
        Stage(
            "retreat",
            lambda entry: _set(entry, arm, entry[arm].moved((0.0, 0.0, config.approach_height))),
            speed=config.fine_speed,
        ),
    ]


def _hold() -> Stage:
    return Stage("hold", lambda entry: entry)


def _resting_center(expert: Expert, name: str, xy: np.ndarray, support: float | None = None) -> np.ndarray:
    """Where the object's center rests at xy: on the table, or on a surface at height `support`."""
    half = 0.5 * expert.scene.object(name).spec.size[2]
    z = expert.scene.rest_height(name) if support is None else support + half
    return np.array([xy[0], xy[1], z])


def _top(expert: Expert, name: str) -> float:
    """Height of the object's top face, m (upright objects)."""
    return float(expert.scene.position(name)[2] + 0.5 * expert.scene.object(name).spec.size[2])


def _aligned_yaw(expert: Expert, top: str, base: str, arm: int) -> Callable[[float], float]:
    """Hand yaw that turns the held block `top` parallel to `base` (modulo 90 deg), closest to the
    entry yaw; from the block's yaw in the hand, which stays put while it is held."""

    def hand_yaw(entry_yaw: float) -> float:
        in_hand = expert.object_yaw(top) - expert.hand_yaw(expert.tcp(arm)[:3, :3])
        return expert.choose_yaw(expert.object_yaw(base) - in_hand, np.pi / 2, entry_yaw, expert.scene.position(base))

    return hand_yaw


# ------------------------------------------------------------------------- Panda


def _panda_pick_up(expert: Expert) -> tuple[Stage, ...]:
    return (*_pick(expert, expert.task.target, 0), _hold())


def _panda_place_on_pad(expert: Expert) -> tuple[Stage, ...]:
    task, scene = expert.task, expert.scene
    where = lambda: _resting_center(expert, task.target, scene.position(task.destination))
    return (*_pick(expert, task.target, 0), *_place_stages(expert, task.target, 0, where), _hold())


def _panda_stack(expert: Expert) -> tuple[Stage, ...]:
    task, scene = expert.task, expert.scene
    def where() -> np.ndarray:
        return _resting_center(expert, task.target, scene.position(task.destination), _top(expert, task.destination))

    yaw = _aligned_yaw(expert, task.target, task.destination, 0)
    return (*_pick(expert, task.target, 0), *_place_stages(expert, task.target, 0, where, yaw), _hold())


def _panda_next_to(expert: Expert) -> tuple[Stage, ...]:
    task = expert.task
    side = _BesideChoice(expert, task.target, task.destination)
    where = lambda: _resting_center(expert, task.target, side.point())
    return (*_pick(expert, task.target, 0), *_place_stages(expert, task.target, 0, where, side.hand_yaw), _hold())


class _BesideChoice:
    """Where "next to" puts the block: `ExpertConfig.next_to_distance` from the other block's
    center, on the side the block comes from if that side is free (else the nearest free
    direction, 30 deg steps), the fingers opening across that direction. Chosen once, the first
    time the transport asks."""

    def __init__(self, expert: Expert, name: str, other: str):
        self.expert, self.name, self.other = expert, name, other
        self._direction: np.ndarray | None = None

    def _choose(self) -> np.ndarray:
        expert, scene = self.expert, self.expert.scene
        here, there = scene.position(self.name)[:2], scene.position(self.other)[:2]
        away = here - there
        base = np.arctan2(away[1], away[0]) if np.linalg.norm(away) > 1e-6 else np.pi / 2
        x_min, x_max, y_min, y_max = scene.workspace
        obstacles = [
            (scene.position(o.spec.name)[:2], o.spec.footprint_radius)
            for o in scene.objects
            if o.spec.movable and o.spec.name not in (self.name, self.other)
        ]
        distance, half = expert.config.next_to_distance, scene.object(self.name).spec.footprint_radius
        for turn in np.radians([0, 30, -30, 60, -60, 90, -90, 120, -120, 150, -150, 180]):
            u = np.array([np.cos(base + turn), np.sin(base + turn)])
            point = there + distance * u
            inside = x_min + half <= point[0] <= x_max - half and y_min + half <= point[1] <= y_max - half
            # the block and its open fingers (0.06 m to either side, across u) keep clear
            across = 0.06 * np.array([-u[1], u[0]])
            spots = (point, point + across, point - across)
            free = all(np.linalg.norm(f - c) >= r + half for f in spots for c, r in obstacles)
            if inside and free:
                return u
        return np.array([np.cos(base), np.sin(base)])

    def point(self) -> np.ndarray:
        """(2,) the block's center xy when placed."""
        if self._direction is None:
            self._direction = self._choose()
        return self.expert.scene.position(self.other)[:2] + self.expert.config.next_to_distance * self._direction

    def hand_yaw(self, entry_yaw: float) -> float:
        """The hand yaw closest to the entry's that opens the fingers across the placing direction."""
        point = np.array([*self.point(), 0.0])
        facing = float(np.arctan2(self._direction[1], self._direction[0]))
        return self.expert.choose_yaw(facing, np.pi, entry_yaw, point)


def _panda_push(expert: Expert) -> tuple[Stage, ...]:
    """Closed fingers behind the block at push height, push along the direction, back off, retreat.
    The fingertips' wide face (normal: the hand's x axis) faces the push direction whatever the
    block's yaw: a block met at a corner turns until a face lies flat on them, then slides
    straight (a hand turned parallel to a skewed face let the block slip sideways along it)."""
    task, scene, config, geometry = expert.task, expert.scene, expert.config, expert.geometry
    name, direction = task.target, np.array([*task.direction, 0.0])
    size = np.asarray(scene.object(name).spec.size)
    closed = expert.closed[0]

    heading = float(np.arctan2(direction[1], direction[0]))
    block = scene.position(name)
    rotation = expert.down(expert.choose_yaw(heading, np.pi, expert.natural_yaw(0, block), block))

    def behind(entry: Goal, above: float) -> Goal:
        block = scene.rotation(name)
        reach = 0.5 * (size[0] * abs(direction @ block[:, 0]) + size[1] * abs(direction @ block[:, 1]))
        pusher = sum(h * abs(direction @ rotation[:, i]) for i, h in enumerate(geometry.pusher))
        start = scene.position(name) - direction * (reach + pusher + config.push_clearance)
        start[2] = scene.rest_height(name) + geometry.grasp_height + above
        return _set(entry, 0, ArmGoal(start, rotation, closed))

    def pushed(entry: Goal) -> Goal:
        travel = config.push_clearance + config.push_distance
        return _set(entry, 0, entry[0].moved(direction * travel))

    over = lambda: expert.in_column(0, behind((), 0.0)[0], config.approach_height)
    return (
        Stage("approach", lambda entry: behind(entry, config.approach_height), skip=over),
        Stage("descend", lambda entry: behind(entry, 0.0), speed=config.fine_speed),
        Stage("push", pushed, speed=config.push_speed),
        Stage("back off", lambda entry: _set(entry, 0, entry[0].moved(-0.015 * direction)), speed=config.fine_speed),
        Stage("retreat", lambda entry: _set(entry, 0, entry[0].moved((0.0, 0.0, config.approach_height)))),
        _hold(),
    )


# ------------------------------------------------------------------------- ALOHA

#: How far from its base's vertical axis an ALOHA arm reaches an object on the table from above,
#: m: 0.1 m past the table's center line straight ahead (the figure of the task suite's handover
#: preconditions), less to the sides.
ALOHA_REACH = 0.57
#: Height of the cube's center at a handover, m; it happens midway between the arms' bases.
HANDOVER_HEIGHT = 0.2
#: How much shallower than a table grasp the receiver holds the cube, m: at the same depth the two
#: grippers' finger capsules would come within the IK's minimum distance as it closes (the IK then
#: holds the gripper open); 1 cm shallower, the grip slips once the giver lets go.
RECEIVE_SHALLOWER = 0.003
#: The receiver's rotation in the giver's frame: its fingers point back at the giver (-x) and
#: close along the giver's z axis, on the two faces the giver's fingers leave free.
_RECEIVING = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def _side(expert: Expert, arm: int) -> float:
    """-1 for the arm standing at -x (left), +1 for the one at +x (right)."""
    return float(np.sign(expert.robot.fk(expert.robot.spec.home)[arm][0, 3]))


def _reaches(expert: Expert, arm: int, xy: np.ndarray) -> bool:
    """The arm reaches a point of the table from above (within ALOHA_REACH of its base)."""
    return float(np.linalg.norm(np.asarray(xy)[:2] - expert.bases[arm, :2])) <= ALOHA_REACH


def _nearest_arms(expert: Expert, position: np.ndarray) -> list[int]:
    """The arms that reach `position` from above, nearest first (all arms if none does)."""
    arms = sorted(range(len(expert.grippers)), key=lambda a: float(np.linalg.norm(expert.bases[a, :2] - position[:2])))
    return [a for a in arms if _reaches(expert, a, position)] or arms


def _holder(expert: Expert, name: str) -> int | None:
    """The arm that holds the object, or None."""
    return next((a for a in range(len(expert.grippers)) if expert.held(name, a)), None)


def _facing(expert: Expert, arm: int, position: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) of a horizontal ALOHA gripper at `position` (3,) pointing away from its
    arm's base (its natural yaw there), fingers side by side."""
    return _rz(expert.natural_yaw(arm, position))


def _facing_goal(expert: Expert, arm: int, local: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), rotation (3, 3)) of a horizontal gripper that holds a point at `local` (3,)
    in its frame at world `center` (3,), pointing away from its base (a fixed point: the
    pointing depends on where the gripper ends up)."""
    position = center - local
    for _ in range(3):
        rotation = _facing(expert, arm, position)
        position = center - rotation @ local
    return position, rotation


def _turn_back(expert: Expert, arm: int) -> Stage:
    """Pitch-first robots: a fingers-down hand turns back to the natural yaw at its position
    before it pitches up (a hand that is not fingers down keeps its rotation)."""

    def goal(entry: Goal) -> Goal:
        target = entry[arm]
        fingers_down = target.rotation @ expert.geometry.down.T
        if abs(fingers_down[2, 2] - 1.0) > 1e-3:
            return entry
        rotation = expert.down(expert.natural_yaw(arm, target.position))
        return _set(entry, arm, ArmGoal(target.position, rotation, target.gripper))

    return Stage("turn back", goal)


def _free_spot(expert: Expert, name: str) -> np.ndarray:
    """A table point on the center line (x = 0) clear of the other objects, closest to the
    object's y, where one arm leaves the object for the other (xy, m)."""
    scene = expert.scene
    radius = scene.object(name).spec.footprint_radius
    others = [
        (scene.position(o.spec.name)[:2], o.spec.footprint_radius)
        for o in scene.objects
        if o.spec.movable and o.spec.name != name
    ]
    y_min, y_max = scene.workspace[2] + radius, scene.workspace[3] - radius
    candidates = sorted(np.linspace(y_min, y_max, 41), key=lambda y: abs(y - scene.position(name)[1]))
    for y in candidates:
        xy = np.array([0.0, y])
        if all(np.linalg.norm(xy - c) >= r + radius + 0.03 for c, r in others):
            return xy
    return np.array([0.0, candidates[0]])


def _relay(
    expert: Expert, name: str, giver: int, taker: int, grasp_height: float | None = None, toward_top: float = 0.0
) -> list[Stage]:
    """Hand an object from one arm to the other through the table: the giver picks it (unless it
    holds it already) and puts it on a free spot of the center line; it goes back home while the
    taker comes to pick it there."""
    spot: dict[str, np.ndarray] = {}

    def where() -> np.ndarray:
        if "xy" not in spot:
            spot["xy"] = _free_spot(expert, name)
        return _resting_center(expert, name, spot["xy"])

    taker_pick = _pick_stages(expert, name, taker, grasp_height, toward_top)
    approach = taker_pick[0]
    # the giver goes home while the taker approaches the spot
    both = Stage("home and approach", lambda entry: approach.goal(_set(entry, giver, expert.home[giver])))
    placed = [
        *_pick(expert, name, giver, grasp_height),
        *_place_stages(expert, name, giver, where),
        _turn_back(expert, giver),
    ]
    return [*placed, both, *taker_pick[1:]]


def _aloha_stack(expert: Expert) -> tuple[Stage, ...]:
    """One arm stacks when it reaches both cubes (the nearer to the cube, or the one holding it);
    otherwise the arm that reaches the cube relays it to the one that reaches the base."""
    task, scene = expert.task, expert.scene
    top, base = task.target, task.destination
    where = lambda: _resting_center(expert, top, scene.position(base), _top(expert, base))
    holder = _holder(expert, top)
    reach_base = [a for a in range(len(expert.grippers)) if _reaches(expert, a, scene.position(base))]
    fetch = [holder] if holder is not None else _nearest_arms(expert, scene.position(top))
    both = [a for a in fetch if a in reach_base]
    if both:
        arm = both[0]
        stages = _pick(expert, top, arm)
    else:
        giver, arm = fetch[0], 1 - fetch[0]
        stages = _relay(expert, top, giver, arm)
    yaw = _aligned_yaw(expert, top, base, arm)
    return (*stages, *_place_stages(expert, top, arm, where, yaw), _hold())


def _aloha_handover(expert: Expert) -> tuple[Stage, ...]:
    """The giver picks the cube top-down (unless it holds it), lifts it and presents it midway
    between the arms, its gripper horizontal, pointing at the receiver; the receiver comes in
    along the giver's fingers, its own turned across them (they close on the two faces the
    giver's leave free), closes, the giver opens, backs off and goes home."""
    task, config = expert.task, expert.config
    name = task.target
    giver = next(a for a, g in enumerate(expert.grippers) if g.spec.name == task.giver)
    receiver = next(a for a, g in enumerate(expert.grippers) if g.spec.name == task.receiver)
    point = np.array([*expert.bases[:, :2].mean(axis=0), HANDOVER_HEIGHT])
    height = expert.geometry.grasp_height
    held_by_giver = lambda: expert.held(name, giver)
    def present(entry: Goal) -> Goal:
        position, rotation = _facing_goal(expert, giver, expert.in_hand(name, giver)[0], point)
        goal = _set(entry, giver, ArmGoal(position, rotation, expert.closed[giver]))
        return _set(goal, receiver, _receiving(expert.open[receiver], point, rotation, config.approach_height))

    def _receiving(gripper: float, cube: np.ndarray, giver_rotation: np.ndarray, back: float) -> ArmGoal:
        rotation = giver_rotation @ _RECEIVING
        return ArmGoal(cube - rotation[:, 0] * (height + RECEIVE_SHALLOWER + back), rotation, gripper)

    def take(entry: Goal) -> Goal:
        cube = expert.scene.position(name)
        return _set(entry, receiver, _receiving(expert.open[receiver], cube, entry[giver].rotation, 0.0))

    def release(entry: Goal) -> Goal:
        # The receiver stops squeezing meanwhile: the IK sees its fingers where they are commanded,
        # through the cube and near the giver's, and would hold both arms, the giver's opening too.
        squeezed = float(expert.scene.servo.state.command[expert.grippers[receiver].channel])
        goal = _set(entry, giver, entry[giver].moved(gripper=expert.open[giver]))
        return _set(goal, receiver, entry[receiver].moved(gripper=squeezed))

    def back_off(entry: Goal) -> Goal:
        goal = _set(entry, receiver, entry[receiver].moved(gripper=expert.closed[receiver]))
        return _set(goal, giver, entry[giver].moved(entry[giver].rotation[:, 0] * -config.approach_height))

    return (
        *_pick(expert, name, giver),
        _turn_back(expert, giver),
        Stage("present", present, requires=held_by_giver),
        Stage("take", take, requires=held_by_giver, speed=config.fine_speed),
        Stage(
            "grasp",
            lambda entry: _set(entry, receiver, entry[receiver].moved(gripper=expert.closed[receiver])),
            gate=expert.closed_on(name, receiver),
            requires=held_by_giver,
        ),
        Stage("release", release),
        Stage("back off", back_off, speed=config.fine_speed),
        Stage("home", lambda entry: _set(entry, giver, expert.home[giver].moved(gripper=expert.open[giver]))),
        _hold(),
    )


def _peg_pose(expert: Expert, arm: int, end: np.ndarray, twist: bool) -> ArmGoal:
    """The held peg vertical, its lower end at `end` (3,); the gripper near horizontal at its
    natural yaw, and with `twist` turned about the peg so that its square section lies parallel
    to the socket's hole (a turn about the vertical that pitch-first arms make only once upright,
    their wrist bent)."""
    scene = expert.scene
    length = scene.object("peg").spec.size[0]
    local, turn = expert.in_hand("peg", arm)
    axis = turn[:, 0] * np.sign(turn[:, 0] @ -local)  # along the peg, toward the grip: up
    facing = _facing(expert, arm, end)
    rotation = _align(facing @ axis, np.array([0.0, 0.0, 1.0])) @ facing
    if twist:
        across = rotation @ turn[:, 1]
        rotation = _rz(_wrap(expert.object_yaw("socket") - np.arctan2(across[1], across[0]), np.pi / 2)) @ rotation
    lower = local - 0.5 * length * axis
    return ArmGoal(end - rotation @ lower, rotation, expert.closed[arm])


def _lowered(expert: Expert, arm: int, entry: ArmGoal, end: np.ndarray) -> ArmGoal:
    """The gripper's goal, its rotation kept from `entry`, that moves the held peg's lower end
    (where it is now) to `end` (3,): the measured error of the end is added to where the servo
    has the gripper now (re-deriving the rotation from the peg's tilt in the grip instead would
    chase the peg as it pivots between the fingers)."""
    scene = expert.scene
    ends = scene.position("peg") + np.outer((-0.5, 0.5), scene.rotation("peg")[:, 0]) * scene.object("peg").spec.size[0]
    lower = ends[np.argmin(ends[:, 2])]
    commanded = expert.robot.fk(scene.servo.state.q)[arm][:3, 3]
    return ArmGoal(commanded + end - lower, entry.rotation, entry.gripper)


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3, 3) that turns unit vector a onto unit vector b."""
    axis = np.cross(a, b)
    angle = np.arctan2(np.linalg.norm(axis), a @ b)
    if np.linalg.norm(axis) < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def _insert_arm(expert: Expert, peg: np.ndarray, socket: np.ndarray) -> tuple[int, int | None]:
    """(the arm that inserts, the arm that first relays the peg to it through the table, or None).

    The inserting arm holds the peg upright above the socket, its gripper horizontal, which it
    cannot do closer than INSERT_NEAR to its own side of the table; it takes the peg itself when
    it reaches it from above (the nearer arm, if both can)."""
    arms = range(len(expert.grippers))
    inserts = [a for a in arms if _side(expert, a) * socket[0] <= INSERT_NEAR]
    holder = _holder(expert, "peg")
    if holder is not None:
        return (holder, None) if holder in inserts else (1 - holder, holder)
    direct = [a for a in _nearest_arms(expert, peg) if a in inserts and _reaches(expert, a, peg)]
    if direct:
        return direct[0], None
    return inserts[0], 1 - inserts[0]


#: The peg hangs in a two-point grip and swings after a move: it is lowered into the hole once it
#: hangs within this angle of the vertical, rad.
PEG_SETTLED = np.radians(3.0)
#: How far an arm's upright peg may be from the table's center line toward its own base, m
#: (the gripper horizontal there needs room to fold the arm).
INSERT_NEAR = 0.05


def _aloha_insert(expert: Expert) -> tuple[Stage, ...]:
    """An arm grasps the peg top-down across its width, 2 cm from the end that turns up (after a
    relay through the table if the other arm reaches the peg), lifts it, turns it upright in
    place (gripper horizontal), carries it above the socket, twists it parallel to the hole,
    waits for it to hang still (PEG_SETTLED), lowers it in, lets go and retreats."""
    scene, config = expert.scene, expert.config
    arm, relay = _insert_arm(expert, scene.position("peg"), scene.position("socket"))
    size = scene.object("socket").spec.size
    rim = lambda: scene.position("socket")[2] + 0.5 * size[2]
    hole = lambda depth: np.array([*scene.position("socket")[:2], rim() - depth])
    held = lambda: expert.held("peg", arm)
    carried = lambda: expert.carried("peg", arm)
    height = expert.geometry.peg_grasp_height
    if relay is None:
        pick = _pick(expert, "peg", arm, height, toward_top=0.02)
    else:
        pick = _relay(expert, "peg", relay, arm, height, toward_top=0.02)

    def upright(entry: Goal) -> Goal:
        here = entry[arm].position
        return _set(entry, arm, _peg_pose(expert, arm, np.array([here[0], here[1], hole(-0.03)[2]]), False))

    return (
        *pick,
        _turn_back(expert, arm),
        Stage("upright", upright, requires=carried),
        Stage("over", lambda entry: _set(entry, arm, _peg_pose(expert, arm, hole(-0.03), False)), requires=carried),
        Stage(
            "twist",
            lambda entry: _set(entry, arm, _peg_pose(expert, arm, hole(-0.03), True)),
            gate=lambda: abs(scene.rotation("peg")[2, 0]) >= np.cos(PEG_SETTLED),
            requires=carried,
        ),
        Stage(
            "insert",
            lambda entry: _set(entry, arm, _lowered(expert, arm, entry[arm], hole(0.018))),
            requires=held,
            speed=config.fine_speed,
        ),
        Stage("release", lambda entry: _set(entry, arm, entry[arm].moved(gripper=expert.open[arm]))),
        Stage("retreat", lambda entry: _set(entry, arm, entry[arm].moved((0.0, 0.0, config.approach_height)))),
        _hold(),
    )


_PLANNERS: dict[str, dict[str, Callable[[Expert], tuple[Stage, ...]]]] = {
    "panda": {
        "pick_up": _panda_pick_up,
        "place_on_pad": _panda_place_on_pad,
        "stack": _panda_stack,
        "push": _panda_push,
        "slide": _panda_push,
        "next_to": _panda_next_to,
    },
    "aloha": {"handover": _aloha_handover, "insert": _aloha_insert, "stack": _aloha_stack},
}


def make_expert(scene: Scene, task: Task, config: ExpertConfig = ExpertConfig()) -> Expert:
    """The scripted expert for a task in a scene (a new one per instruction)."""
    return Expert(scene, task, config)
