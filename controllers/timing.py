"""Ruckig time parameterization: one joint target per control cycle -> jerk-limited setpoints.

Each control cycle the servo receives one joint target u_j (shape (n,)). From its setpoint state
(q, v, a) it plans, with Ruckig, a time-optimal jerk-limited trajectory that reaches u_j with the
*stream velocity* (u_j - u_{j-1}) / T no sooner than one control period T, and executes the first
T of it at servo rate. The stream velocity keeps a stream of targets moving instead of stopping at
every target; it is capped so that the robot can still brake before a position limit.

The rollout (`bicpo_wbc.rollout`) evaluates exactly these trajectories at t = T, so it predicts the
servo's setpoints bit for bit.

Never set Ruckig's intermediate waypoints here: the community edition sends them to a remote
server. Ruckig also ignores position limits, and its free edition's `position_extrema` misses
some extrema: every degree of freedom that could reach a limit within its trajectory is checked
with the exact range of its jerk profiles (`controllers.extrema`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory

from controllers.errors import InvalidStateError, InvalidTargetError, TrajectoryError
from controllers.extrema import trajectory_position_range
from robots.spec import POSITION_SLACK, RobotSpec

#: Relative slack on velocity and acceleration bounds for round-off in Ruckig's own output.
_BOUND_SLACK = 1e-6
#: Slack on position limits (rad or m) that a trajectory must keep to be taken before the next,
#: more cautious attempt is tried; the last attempt is taken within POSITION_SLACK.
PREFERRED_SLACK = 1e-9


@dataclass(frozen=True)
class ServoState:
    """The servo's setpoint state at a control-cycle boundary.

    Attributes:
        q: (n,) setpoint positions (rad or m).
        v: (n,) setpoint velocities.
        a: (n,) setpoint accelerations.
        command: (n,) the target of the cycle that just ended, u_{j-1}; it sets the stream
            velocity of the next cycle.
    """

    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    command: np.ndarray

    @classmethod
    def at_rest(cls, q: np.ndarray) -> "ServoState":
        """A robot standing still at q, whose last command was q."""
        q = np.array(q, dtype=np.float64)
        return cls(q=q, v=np.zeros_like(q), a=np.zeros_like(q), command=q.copy())

    def vector(self) -> np.ndarray:
        """[q; v; a], shape (3n,): the state h of the paper's rollout (eq:roll_step)."""
        return np.concatenate([self.q, self.v, self.a])


@dataclass(frozen=True)
class CyclePlan:
    """The trajectory of one control cycle.

    Attributes:
        trajectory: the Ruckig trajectory, t = 0 at the start of the cycle.
        period: the cycle's duration T (s): servo ticks per cycle times the servo period.
        target: (n,) the cycle's joint target.
    """

    trajectory: Trajectory
    period: float
    target: np.ndarray

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Setpoint (q, v, a), each (n,), at time t in [0, T] of the cycle."""
        q, v, a = self.trajectory.at_time(t)
        return np.array(q), np.array(v), np.array(a)

    def end_state(self) -> ServoState:
        """The setpoint state at t = T, where the next cycle starts."""
        q, v, a = self.sample(self.period)
        return ServoState(q=q, v=v, a=a, command=self.target)


class JointTiming:
    """Plans each control cycle's Ruckig trajectory within a robot's limits.

    Args:
        spec: the robot's limits and periods.
    """

    def __init__(self, spec: RobotSpec):
        self.spec = spec
        self.n = spec.n
        self._q_min, self._q_max = spec.position_min, spec.position_max
        self._v_max, self._a_max, self._j_max = spec.velocity_max, spec.acceleration_max, spec.jerk_max
        self._otg = Ruckig(self.n)
        self._input = InputParameter(self.n)
        self._input.max_velocity = self._v_max
        self._input.max_acceleration = self._a_max
        self._input.max_jerk = self._j_max
        self._input.minimum_duration = spec.control_period
        self._input.target_acceleration = np.zeros(self.n)
        self._cycle_end = spec.servo_steps_per_cycle * spec.servo_period
        self._zeros = np.zeros(self.n)
        self._scratch = Trajectory(self.n)
        # Constants of the braking-speed bound in stream_velocity.
        self._lag = self._a_max / (2 * self._j_max)
        self._lag_sq = self._lag**2
        self._two_over_a = 2 / self._a_max

    # ------------------------------------------------------------------------------ checks

    def check_target(self, target: np.ndarray, *, name: str = "target") -> np.ndarray:
        """Return the target as float64 (n,), or raise InvalidTargetError naming the problem."""
        target = np.asarray(target, dtype=np.float64)
        if target.shape != (self.n,):
            raise InvalidTargetError(f"{name} has shape {target.shape}, expected ({self.n},)")
        bad = ~np.isfinite(target)
        if bad.any():
            raise InvalidTargetError(f"{name} is non-finite at channels {self._names(bad)}")
        outside = (target < self._q_min - POSITION_SLACK) | (target > self._q_max + POSITION_SLACK)
        if outside.any():
            detail = "; ".join(
                f"{self.spec.channel_names[i]}={target[i]:.6g} not in [{self._q_min[i]:.6g}, {self._q_max[i]:.6g}]"
                for i in np.flatnonzero(outside)
            )
            raise InvalidTargetError(f"{name} outside the position limits: {detail}")
        return target

    def check_state(self, state: ServoState) -> None:
        """Raise InvalidStateError unless the state is finite, of shape (n,), within limits."""
        fields = ("q", "v", "a", "command")
        values = [np.asarray(getattr(state, field)) for field in fields]
        for field, value in zip(fields, values):
            if value.shape != (self.n,):
                raise InvalidStateError(f"state.{field} has shape {value.shape}, expected ({self.n},)")
        stacked = np.stack(values)
        if not np.isfinite(stacked).all():
            field = fields[int(np.flatnonzero(~np.isfinite(stacked).all(axis=1))[0])]
            raise InvalidStateError(f"state.{field} is non-finite at channels {self._names(~np.isfinite(getattr(state, field)))}")
        for field, bound in (("v", self._v_max), ("a", self._a_max)):
            over = np.abs(getattr(state, field)) > bound * (1 + _BOUND_SLACK)
            if over.any():
                raise InvalidStateError(f"state.{field} exceeds its limit at channels {self._names(over)}")
        outside = (state.q < self._q_min - POSITION_SLACK) | (state.q > self._q_max + POSITION_SLACK)
        if outside.any():
            raise InvalidStateError(f"state.q outside the position limits at channels {self._names(outside)}")

    def _names(self, mask: np.ndarray) -> list[str]:
        return [self.spec.channel_names[i] for i in np.flatnonzero(mask)]

    # ------------------------------------------------------------------------------ planning

    def stream_velocity(self, previous: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Velocity (..., n) at which the cycle reaches its target: (u_j - u_{j-1}) / T, capped by
        v_max and by the speed from which the robot can still brake before the position limit
        it is heading to (jerk-limited braking distance v^2/(2a) + v a/(2j) <= distance)."""
        velocity = (target - previous) / self.spec.control_period
        distance = np.where(velocity > 0, self._q_max - target, target - self._q_min)
        brakeable = self._a_max * (np.sqrt(self._lag_sq + self._two_over_a * np.maximum(distance, 0.0)) - self._lag)
        return np.sign(velocity) * np.minimum(np.abs(velocity), np.minimum(self._v_max, brakeable))

    def plan(self, state: ServoState, target: np.ndarray) -> CyclePlan:
        """Plan the cycle from `state` toward `target` (n,).

        Raises:
            InvalidTargetError: the target is malformed or outside the position limits.
            TrajectoryError: Ruckig fails, or its trajectory leaves the position limits even
                when the target is to be reached at rest.
        """
        target = self.check_target(target)
        trajectory = Trajectory(self.n)
        self._set_current(state.q, state.v, state.a)
        self._solve(trajectory, target, self.stream_velocity(state.command, target))
        return CyclePlan(trajectory=trajectory, period=self._cycle_end, target=target)

    def step(self, state: ServoState, target: np.ndarray) -> ServoState:
        """The setpoint state one control period after `state`, commanded with `target` (n,)."""
        return self.run_checked(state, self.check_target(target)[None, :])

    def run_checked(self, state: ServoState, targets: np.ndarray) -> ServoState:
        """The setpoint state after executing targets (k, n), one per control cycle.

        The targets must already have passed `check_target` (float64, finite, within limits).
        This is the rollout's hot path: stream velocities for all k cycles at once, and each
        cycle's end state handed to the next as Ruckig's own lists.
        """
        previous = np.vstack([state.command[None, :], targets[:-1]])
        stream = self.stream_velocity(previous, targets)
        trajectory = self._scratch
        q, v, a = state.q, state.v, state.a
        for target, target_velocity in zip(targets, stream):
            self._set_current(q, v, a)
            self._solve(trajectory, target, target_velocity)
            q, v, a = trajectory.at_time(self._cycle_end)
        return ServoState(q=np.array(q), v=np.array(v), a=np.array(a), command=targets[-1].copy())

    def _set_current(self, q, v, a) -> None:
        self._input.current_position = q
        self._input.current_velocity = v
        self._input.current_acceleration = a
        self._start = np.asarray(q, dtype=np.float64)
        self._start_speed = np.abs(np.asarray(v, dtype=np.float64))

    def _solve(self, trajectory: Trajectory, target: np.ndarray, stream_velocity: np.ndarray) -> None:
        """Fill `trajectory` with the cycle's Ruckig trajectory from the current input state,
        checked against the limits: toward the target at its stream velocity, time-synchronized;
        if that leaves the limits, at rest; if that still does (a synchronized degree of freedom
        slowed down to the others' duration can wander past a target at a limit), at rest with
        every degree of freedom time-optimal on its own. Each attempt must keep PREFERRED_SLACK;
        the last is also taken within POSITION_SLACK (Ruckig's round-off at a limit)."""
        inp = self._input
        inp.target_position = target
        attempts = (
            (stream_velocity, Synchronization.Time),
            (self._zeros, Synchronization.Time),
            (self._zeros, Synchronization.No),
        )
        for target_velocity, synchronization in attempts:
            inp.target_velocity = target_velocity
            inp.synchronization = synchronization
            result = self._otg.calculate(inp, trajectory)
            if result not in (Result.Working, Result.Finished):
                raise TrajectoryError(
                    f"Ruckig returned {result} for target {target.tolist()} from q {list(inp.current_position)}"
                )
            if self._within_limits(trajectory, PREFERRED_SLACK):
                return
        if self._within_limits(trajectory, POSITION_SLACK):  # at rest, unsynchronized: round-off only
            return
        raise TrajectoryError(
            f"no trajectory to target {target.tolist()} from q {list(inp.current_position)}, "
            f"v {list(inp.current_velocity)} stays inside the position limits"
        )

    def _within_limits(self, trajectory: Trajectory, slack: float) -> bool:
        """Whether the whole trajectory stays inside the position limits (with `slack`, rad or m).

        Over a trajectory of duration D from velocity v0, |a| <= a_max and |v| <= v_max give
        |v(t)| <= V = min(v_max, |v0| + a_max D), so every position lies within V D of the start.
        Degrees of freedom farther than that from their limits cannot reach them; the others are
        checked with the exact range of their jerk profiles."""
        duration = trajectory.duration
        reach = np.minimum(self._v_max, self._start_speed + self._a_max * duration) * duration
        near = (self._start - reach < self._q_min) | (self._start + reach > self._q_max)
        if not near.any():
            return True
        dofs = np.flatnonzero(near)
        low, high = trajectory_position_range(trajectory, dofs)
        return bool(
            np.all(low >= self._q_min[dofs] - slack) and np.all(high <= self._q_max[dofs] + slack)
        )

    def setpoints(self, plan: CyclePlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Servo-rate setpoints of one cycle at t = dt, 2 dt, ..., T.

        Returns:
            q, v, a: each (S, n), S = servo ticks per control cycle.
        """
        steps = self.spec.servo_steps_per_cycle
        samples = [plan.trajectory.at_time(i * self.spec.servo_period) for i in range(1, steps + 1)]
        q, v, a = (np.array(x) for x in zip(*samples))
        return q, v, a
