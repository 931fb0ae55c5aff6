"""The expert runtime: a plan of stages, run as a chunk source with alignment "handoff".

An expert (`Expert`) is a `ChunkSource`: at each request it returns the task-space chunk (H, d_a)
(layout of `controllers.task_space.task_space_layout`) that starts at the handoff cycle r + k,
sampled from its plan and replanned from the current state: it reads the object poses from the
scene at request time and starts from the rolled handoff, the end-effector pose of the last
outgoing command u_{r+k-1} (`request.handoff.handoff.command`). That pose, not
`request.handoff.ee_poses` (the setpoint at r + k, which lags the command stream by up to a few
mrad while a joint moves at 1 rad/s), is what the new chunk continues: starting from the
setpoint, a_0 would step back by that lag, a velocity dip that the servo's acceleration limits
turn into a growing lag.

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
continues its descent. Between goals the end effector moves as `bicpo_wbc.sim.experts.motion`
describes. The gripper command ramps toward its goal at 95% of the channel's speed limit, which
the IK also enforces, slowing down before the goal. Gripper: open = the channel's maximum,
closed = its minimum (0 on the Panda, 0.002 m on ALOHA).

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
from bicpo_wbc.sim.experts.motion import (
    ArmGoal,
    Goal,
    Heading,
    Motion,
    closest_yaw,
    pose_errors,
    rz,
    world_heading,
    yaw_of,
)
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


# ---------------------------------------------------------------------------------- stages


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
        min_duration: (start, goal) -> the shortest time its motion may take, s, beside the
            peak speeds (e.g. from the joint speeds the move needs near a singularity).
    """

    name: str
    goal: Callable[[Goal], Goal]
    gate: Callable[[], bool] | None = None
    requires: Callable[[], bool] | None = None
    speed: float | None = None
    skip: Callable[[], bool] | None = None
    min_duration: Callable[[Goal, Goal], float] | None = None


@dataclass
class _Span:
    """A stage's place on the timeline: its goal and its motion's start and end, s."""

    index: int
    goal: Goal
    start: float
    end: float
    motion: Motion | None = None


# ---------------------------------------------------------------------------------- the expert


class Expert:
    """A scripted expert for one instruction: a ChunkSource with alignment "handoff".

    Args:
        scene: the scene it acts in (it reads object poses and contacts at each request).
        task: the instruction.
        planner: the task type's planner (`bicpo_wbc.sim.experts.PLANNERS`): the stages from
            the scene as it is, called at the start and at every restart.
        config: speeds, heights, timeouts.
    """

    alignment = "handoff"

    def __init__(self, scene: Scene, task: Task, planner: Planner, config: ExpertConfig = ExpertConfig()):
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
        self.heading: Heading = self.natural_yaw if self.geometry.pitch_first else world_heading
        self._planner = planner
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
        e0 = pose_errors(poses, span.goal, self.heading)
        span.motion = Motion(span.goal, self.heading, tau, max(span.end, tau + self.period), e0, *rates)
        plan = self._lookahead(span, tau + (self.config.chunk_length + 1) * self.period)
        self._plan = plan
        return self._sample(plan, tau, q)

    def _rates(self, tau: float, poses, velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(de, dde) (n_arms, 6) at the handoff: the previous plan's, if the handoff pose is on it;
        else the handoff's end-effector velocity and no acceleration."""
        for span in self._plan:
            if span.motion is not None and span.start <= tau < span.end:
                planned = span.motion.poses(tau)
                off = pose_errors(poses, tuple(ArmGoal(p, r, 0.0) for p, r in planned), world_heading)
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
        """Time for a stage's move from `start` to `goal` at its peak speeds (and at least its own
        `min_duration`), plus the dwell after a gripper move, s."""
        config = self.config
        speed = config.speed if stage.speed is None else stage.speed
        duration = config.min_duration
        if stage.min_duration is not None:
            duration = max(duration, stage.min_duration(start, goal))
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
            e0 = pose_errors([(g.position, g.rotation) for g in span.goal], goal, self.heading)
            motion = Motion(goal, self.heading, span.end, end, e0, zeros, zeros)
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
        return yaw_of(self.scene.rotation(name))

    def down(self, yaw: float) -> np.ndarray:
        """The fingers-down rotation (3, 3) at a yaw."""
        return rz(yaw) @ self.geometry.down

    def hand_yaw(self, rotation: np.ndarray) -> float:
        """The yaw psi of a fingers-down rotation down(psi) (3, 3)."""
        return yaw_of(rotation @ self.geometry.down.T)

    def natural_yaw(self, arm: int, position: np.ndarray) -> float:
        """The fingers-down yaw at which the arm reaches `position` (3,) without turning its wrist
        about the vertical: the azimuth of the position seen from the arm's base (for both robots
        the home pose's heading is the azimuth of its end effector)."""
        offset = np.asarray(position)[:2] - self.bases[arm, :2]
        return float(np.arctan2(offset[1], offset[0]))

    def choose_yaw(self, angle: float, period: float, reference: float, position: np.ndarray) -> float:
        """The fingers-down yaw congruent to `angle` modulo `period` closest to `reference` among
        those the wrist reaches at `position` (3,) (`HandGeometry.wrist`)."""
        first = closest_yaw(angle, reference, period)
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


#: A planner: the stages of an instruction type's plan for an expert, from the scene as it is.
Planner = Callable[[Expert], tuple[Stage, ...]]
