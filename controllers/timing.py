"""Ruckig time parameterization: one joint target per control cycle -> jerk-limited setpoints.

Each control cycle the servo receives one joint target u_j (shape (n,)). From its setpoint state
(q, v, a) it plans, with Ruckig, a time-optimal jerk-limited trajectory that reaches u_j with the
*stream velocity* (u_j - u_{j-1}) / T no sooner than one control period T, and executes the first
T of it at servo rate. The stream velocity keeps a stream of targets moving instead of stopping at
every target; it is capped so that the robot can still brake before a position limit.

The rollout (`bicpo_wbc.runtime.rollout`) evaluates exactly these trajectories at t = T, so it
predicts the servo's setpoints bit for bit.

Never set Ruckig's intermediate waypoints here: the community edition sends them to a remote
server. Ruckig also ignores position limits, and its free edition's `position_extrema` misses
some extrema: every degree of freedom whose conservative range bound reaches a limit within its
trajectory is checked with the exact range of its jerk profiles (`controllers.extrema`).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, RuckigError, Synchronization, Trajectory

from controllers.errors import InvalidStateError, InvalidTargetError, TrajectoryError, real_array
from controllers.extrema import acceleration_bound, piece_range_bound, position_ranges, unavoidable_range
from robots.spec import POSITION_SLACK, RobotSpec

#: Relative slack on velocity and acceleration bounds for round-off in Ruckig's own output.
_BOUND_SLACK = 1e-6
#: Positions per trajectory that `_Samples` takes for `piece_range_bound`.
SAMPLED_TIMES = 4
#: `JointTiming._exact_ranges` when no degree of freedom needs the exact range.
_NONE_CHECKED: tuple[list[int], list[int], list[float], list[float]] = ([], [], [], [])
#: Ruckig's results for a calculated trajectory.
_CALCULATED = (Result.Working, Result.Finished)
_SYNCHRONIZED, _UNSYNCHRONIZED = Synchronization.Time, Synchronization.No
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


class _Samples:
    """What `piece_range_bound` needs of trajectories, gathered one trajectory after another in
    its layout: the positions at SAMPLED_TIMES times from each one's start to its end (`add`),
    its initial acceleration and h^2 / 8 for the longest time h between two of them, one column
    per degree of freedom.

    Attributes:
        count: the trajectories added.
    """

    __slots__ = ("count", "_rows", "_a0", "_spreads", "_n", "_cycle_end")

    def __init__(self, n: int, cycle_end: float):
        self.count = 0
        self._rows: list[list[float]] = [[] for _ in range(SAMPLED_TIMES)]  # q at each time
        self._a0: list[float] = []
        self._spreads: list[float] = []
        self._n = n
        self._cycle_end = cycle_end

    def add(self, start: list[list[float]], trajectory: Trajectory, at_cycle_end: list[float] | None) -> None:
        """Sample `trajectory`, which starts at `start` [q, v, a] (lists of n) and passes
        `at_cycle_end` (n, or None where the caller has not asked for it) at the end of the
        control cycle, T: at its start, at two times inside, and at its end D. Inside: at T and
        halfway from T to D where T lies in the first half and `at_cycle_end` is given (three
        pieces, the longest max(T, (D - T) / 2)), else twice at D / 2 (halves)."""
        duration, cycle_end, rows = trajectory.duration, self._cycle_end, self._rows
        if at_cycle_end is not None and 2.0 * cycle_end < duration:
            first, second = cycle_end, (cycle_end + duration) * 0.5
            rows[1] += at_cycle_end
            rows[2] += trajectory.at_time(second)[0]
        else:
            first = second = duration * 0.5
            halfway = trajectory.at_time(first)[0]
            rows[1] += halfway
            rows[2] += halfway
        rows[0] += start[0]
        rows[3] += trajectory.at_time(duration)[0]
        self._a0 += start[2]
        step = max(first, second - first, duration - second)
        self._spreads += [step * step * 0.125] * self._n
        self.count += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """positions (SAMPLED_TIMES, m), a0 (m,), spread (m,) (s^2), m = count n, from one copy
        (read-only)."""
        flat: list[float] = []
        for row in self._rows:
            flat += row
        flat += self._a0
        flat += self._spreads
        data = np.frombuffer(struct.pack(f"{len(flat)}d", *flat))
        m = self.count * self._n
        rows = len(self._rows)
        return data[: rows * m].reshape(rows, m), data[rows * m : (rows + 1) * m], data[(rows + 1) * m :]


class JointTiming:
    """Plans each control cycle's Ruckig trajectory within a robot's limits.

    Args:
        spec: the robot's limits and periods.
        exact_everywhere: check every degree of freedom of every trajectory with the exact range
            of its jerk profiles, not only those whose bound reaches a limit. The plans are the
            same, only slower: the reference that tests and benchmarks hold the bound to.
    """

    def __init__(self, spec: RobotSpec, *, exact_everywhere: bool = False):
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
        self._period = spec.control_period
        self._exact_everywhere = exact_everywhere
        rate_bounds = np.stack([self._v_max, self._a_max]) * (1 + _BOUND_SLACK)
        self._q_low, self._q_high = self._q_min - POSITION_SLACK, self._q_max + POSITION_SLACK
        self._state_low = np.stack([self._q_low, -rate_bounds[0], -rate_bounds[1], self._q_low])
        self._state_high = np.stack([self._q_high, rate_bounds[0], rate_bounds[1], self._q_high])
        self._zeros = [0.0] * self.n
        self._tiles: dict[int, tuple[np.ndarray, ...]] = {}  # see _tiled
        # position limits widened by each slack that _first_outside is asked for, lists of n
        self._slack_limits = {
            s: ((self._q_min - s).tolist(), (self._q_max + s).tolist()) for s in (PREFERRED_SLACK, POSITION_SLACK)
        }
        self._scratch: list[Trajectory] = []  # one per cycle of run_checked
        # Constants of the braking-speed bound in stream_velocity.
        self._lag = self._a_max / (2 * self._j_max)
        self._lag_sq = self._lag**2
        self._two_over_a = 2 / self._a_max

    # ------------------------------------------------------------------------------ checks

    def check_target(self, target: np.ndarray, *, name: str = "target") -> np.ndarray:
        """Return the target as float64 (n,), or raise InvalidTargetError naming the problem."""
        target = real_array(target, name, InvalidTargetError)
        if target.shape != (self.n,):
            raise InvalidTargetError(f"{name} has shape {target.shape}, expected ({self.n},)")
        bad = ~np.isfinite(target)
        if bad.any():
            raise InvalidTargetError(f"{name} is non-finite at channels {self._names(bad)}")
        outside = (target < self._q_low) | (target > self._q_high)
        if outside.any():
            raise InvalidTargetError(f"{name} outside the position limits: {self.spec.describe_outside(target, outside)}")
        return target

    def check_state(self, state: ServoState) -> None:
        """Raise InvalidStateError unless the state is finite, of shape (n,), within limits: q and
        the last command u_{j-1} inside the position limits, v and a within theirs."""
        try:
            stacked = np.array([state.q, state.v, state.a, state.command], dtype=np.float64)
        except (TypeError, ValueError):  # ragged fields: named below
            stacked = None
        if stacked is not None and stacked.shape == (4, self.n):
            # one comparison for all four fields (NaN fails it): the common, valid case
            if ((stacked >= self._state_low) & (stacked <= self._state_high)).all():
                return
        fields = ("q", "v", "a", "command")
        values = [real_array(getattr(state, field), f"state.{field}", InvalidStateError) for field in fields]
        for field, value in zip(fields, values):
            if value.shape != (self.n,):
                raise InvalidStateError(f"state.{field} has shape {value.shape}, expected ({self.n},)")
        stacked = np.array(values)
        if not np.isfinite(stacked).all():
            field = fields[int(np.flatnonzero(~np.isfinite(stacked).all(axis=1))[0])]
            raise InvalidStateError(f"state.{field} is non-finite at channels {self._names(~np.isfinite(getattr(state, field)))}")
        over = np.abs(stacked[1:3]) > self._state_high[1:3]
        if over.any():
            row = int(np.argmax(over.any(axis=1)))
            raise InvalidStateError(f"state.{'va'[row]} exceeds its limit at channels {self._names(over[row])}")
        for row, field in ((0, "q"), (3, "command")):
            outside = (stacked[row] < self._q_low) | (stacked[row] > self._q_high)
            if outside.any():
                detail = self.spec.describe_outside(stacked[row], outside)
                raise InvalidStateError(f"state.{field} outside the position limits: {detail}")

    @property
    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bounds (4, n) that `check_state` holds [q; v; a; command] to, low then high (q
        and command within POSITION_SLACK of the position limits, v and a within their
        limits and round-off)."""
        return self._state_low, self._state_high

    def _names(self, mask: np.ndarray) -> list[str]:
        return [self.spec.channel_names[i] for i in np.flatnonzero(mask)]

    # ------------------------------------------------------------------------------ planning

    def stream_velocity(self, previous: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Velocity (..., n) at which the cycle reaches its target: (u_j - u_{j-1}) / T, capped by
        v_max and by the speed from which the robot can still brake before the position limit
        it is heading to (jerk-limited braking distance v^2/(2a) + v a/(2j) <= distance)."""
        velocity = (target - previous) / self._period
        distance = np.where(velocity > 0, self._q_max - target, target - self._q_min)
        brakeable = self._a_max * (np.sqrt(self._lag_sq + self._two_over_a * np.maximum(distance, 0.0)) - self._lag)
        return np.sign(velocity) * np.minimum(np.abs(velocity), np.minimum(self._v_max, brakeable))

    def plan(self, state: ServoState, target: np.ndarray) -> CyclePlan:
        """Plan the cycle from `state` toward `target` (n,).

        Raises:
            InvalidTargetError: the target is malformed or outside the position limits.
            TrajectoryError: Ruckig fails, or its trajectory leaves the position limits even
                when the target is to be reached at rest and the degrees of freedom that leave
                them turn back, or the state's velocity and acceleration carry it past a limit
                whatever the target.
        """
        target = self.check_target(target)
        trajectory = Trajectory(self.n)
        start = [np.asarray(x, dtype=np.float64).tolist() for x in (state.q, state.v, state.a)]
        self._solve(trajectory, start, target.tolist(), self.stream_velocity(state.command, target).tolist())
        return CyclePlan(trajectory=trajectory, period=self._cycle_end, target=target)

    def step(self, state: ServoState, target: np.ndarray) -> ServoState:
        """The setpoint state one control period after `state`, commanded with `target` (n,)."""
        return self.run_checked(state, self.check_target(target)[None, :])

    def run_checked(self, state: ServoState, targets: np.ndarray) -> ServoState:
        """The setpoint state after executing targets (k, n), one per control cycle.

        The targets must already have passed `check_target` (float64, finite, within limits).
        This is the rollout's hot path. It plans the k cycles' first attempts (toward each
        target at its stream velocity) one after another, each from the end state of the one
        before, then checks them against the limits together; the first that leaves them (or
        for which Ruckig finds no profile) is planned again with the more cautious attempts of
        `_solve`, and the cycles after it again from its new end state. Every cycle so gets the
        plan that cycle-by-cycle planning gives.
        """
        previous = np.concatenate((state.command[None, :], targets[:-1]))
        goals, speeds = targets.tolist(), self.stream_velocity(previous, targets).tolist()
        k = len(goals)
        while len(self._scratch) < k:
            self._scratch.append(Trajectory(self.n))
        inp = self._input
        end = np.array([state.q, state.v, state.a], dtype=np.float64).tolist()
        first = 0
        while first < k:
            starts, samples, failed = [], _Samples(self.n, self._cycle_end), False
            inp.synchronization = _SYNCHRONIZED
            for i in range(first, k):
                trajectory = self._scratch[i]
                inp.current_position, inp.current_velocity, inp.current_acceleration = end
                inp.target_position = goals[i]
                inp.target_velocity = speeds[i]
                try:
                    self._calculate(trajectory, goals[i])
                except TrajectoryError:  # replanned below with the cautious attempts, as `plan` does
                    failed = True
                    break
                starts.append(end)
                at_cycle_end = trajectory.at_time(self._cycle_end)
                samples.add(end, trajectory, at_cycle_end[0])
                end = at_cycle_end
            rejected = self._first_outside(self._exact_ranges(self._scratch[first:], samples), PREFERRED_SLACK)
            if rejected is None and not failed:
                break
            if rejected is None:  # no cycle before the failed one left the limits: replan the failed one
                rejected, starts = len(starts), starts + [end]
            cycle = first + rejected
            trajectory = self._scratch[cycle]
            self._solve(trajectory, starts[rejected], goals[cycle], speeds[cycle], first_attempt=1)
            end = trajectory.at_time(self._cycle_end)
            first = cycle + 1
        q, v, a = np.array(end)
        return ServoState(q=q, v=v, a=a, command=targets[-1].copy())

    def _calculate(self, trajectory: Trajectory, target: list[float]) -> None:
        """Fill `trajectory` from the current input parameters, or raise TrajectoryError: Ruckig
        reports some failures as a result and raises others (RuckigError, e.g. no time-optimal
        profile for a degree of freedom)."""
        try:
            result = self._otg.calculate(self._input, trajectory)
        except RuckigError as error:
            reason = str(error).strip().splitlines()[0].removesuffix("input:").strip()
            raise TrajectoryError(
                f"Ruckig failed ({reason}) for target {target} from q {list(self._input.current_position)}"
            ) from error
        if result not in _CALCULATED:
            raise TrajectoryError(
                f"Ruckig returned {result} for target {target} from q {list(self._input.current_position)}"
            )

    def _solve(
        self,
        trajectory: Trajectory,
        start: list[list[float]],
        target: list[float],
        stream_velocity: list[float],
        *,
        first_attempt: int = 0,
    ) -> None:
        """Fill `trajectory` with the cycle's Ruckig trajectory from `start` [q, v, a], checked
        against the limits: toward the target at its stream velocity, time-synchronized; if that
        leaves the limits, at rest; if that still does (a synchronized degree of freedom slowed
        down to the others' duration can wander past a target at a limit), at rest with every
        degree of freedom time-optimal on its own. Each attempt must keep PREFERRED_SLACK; the
        last is also taken within POSITION_SLACK (Ruckig's round-off at a limit, or the small
        overshoot of a target at a limit that its time-optimal profile may make), unless the
        start state's own motion carries it further past a limit than PREFERRED_SLACK
        (`_carried_outside`): then no trajectory stays inside. Where the last attempt leaves
        POSITION_SLACK though the state is not carried outside (a degree of freedom decelerating
        toward a target on its limit, whose profile to rest there overshoots it by micrometres),
        those degrees of freedom turn back before the limit instead and the others keep that
        attempt's profiles (`_turn_back`).
        An attempt for which Ruckig finds no profile (its numerical failures, e.g. "error in step 1"
        for a degree of freedom a few nanoradians from its target while accelerating) passes to
        the next one, as one outside the limits does; when the last finds none either, the cycle
        brakes to rest where it is (`_brake`), checked like the last attempt. The attempts before
        `first_attempt` are skipped (the caller found the first one outside, or Ruckig failed on it).

        Raises:
            TrajectoryError: Ruckig cannot even brake, or the trajectory leaves the limits as above."""
        inp = self._input
        inp.current_position, inp.current_velocity, inp.current_acceleration = start
        inp.target_position = target
        attempts = (
            (stream_velocity, _SYNCHRONIZED),
            (self._zeros, _SYNCHRONIZED),
            (self._zeros, _UNSYNCHRONIZED),
        )
        last, braked = len(attempts) - 1, False
        for attempt in range(first_attempt, len(attempts)):
            inp.target_velocity, inp.synchronization = attempts[attempt]
            try:
                self._calculate(trajectory, target)
            except TrajectoryError:  # Ruckig found no profile for this attempt: the next, more cautious one
                if attempt == last:
                    checked, braked = self._brake(trajectory, start, target), True
                    break
                continue
            checked = self._ranges_of(start, trajectory)
            if self._first_outside(checked, PREFERRED_SLACK) is None:
                return
        carried = self._carried_outside(start)
        if carried.any():
            raise TrajectoryError(
                f"the state q {start[0]}, v {start[1]}, a {start[2]} carries {self._names(carried)} past the "
                "position limits whatever the target: no trajectory stays inside"
            )
        if self._first_outside(checked, POSITION_SLACK) is None:  # at rest, unsynchronized
            return
        if not braked:
            checked = self._turn_back(trajectory, start, target, checked)
            if self._first_outside(checked, POSITION_SLACK) is None:
                return
        raise TrajectoryError(
            f"no trajectory to target {target} from q {list(inp.current_position)}, "
            f"v {list(inp.current_velocity)} stays inside the position limits"
        )

    def _brake(
        self, trajectory: Trajectory, start: list[list[float]], target: list[float]
    ) -> tuple[list[int], list[int], list[float], list[float]]:
        """Fill `trajectory` with the time-optimal stop from `start` (velocity control to rest,
        every degree of freedom on its own): the plan of last resort when Ruckig finds no
        position profile toward the target at all; the next cycle plans from where it stops.
        Returns its exact ranges (`_exact_ranges`).

        Raises:
            TrajectoryError: Ruckig finds no braking profile either."""
        inp = self._input
        inp.control_interface, inp.target_velocity, inp.synchronization = (
            ControlInterface.Velocity, self._zeros, _UNSYNCHRONIZED)  # fmt: skip
        try:
            self._calculate(trajectory, target)
        finally:
            inp.control_interface = ControlInterface.Position
        return self._ranges_of(start, trajectory)

    def _turn_back(
        self,
        trajectory: Trajectory,
        start: list[list[float]],
        target: list[float],
        checked: tuple[list[int], list[int], list[float], list[float]],
    ) -> tuple[list[int], list[int], list[float], list[float]]:
        """Fill `trajectory` with the unsynchronized profiles to `target` at rest, except that each
        degree of freedom whose profile there (its exact range in `checked`) leaves the limits by
        more than POSITION_SLACK heads for v_max T back from its start position, away from the
        limit it would pass: it brakes as hard as the jerk allows and turns back before the limit
        (a profile that must end at rest on a target at the limit cannot brake that hard, and
        passes it by micrometres). The next cycle plans from where it turns. Returns the exact
        ranges (`_exact_ranges`)."""
        q_low, q_high = self._slack_limits[POSITION_SLACK]
        start_q, turned = start[0], list(target)
        for _, dof, low, high in zip(*checked):
            if high > q_high[dof]:
                turned[dof] = max(start_q[dof] - self._v_max[dof] * self._period, self._q_min[dof])
            elif low < q_low[dof]:
                turned[dof] = min(start_q[dof] + self._v_max[dof] * self._period, self._q_max[dof])
        inp = self._input
        inp.target_position, inp.target_velocity, inp.synchronization = turned, self._zeros, _UNSYNCHRONIZED
        try:
            self._calculate(trajectory, turned)
        finally:
            inp.target_position = target
        return self._ranges_of(start, trajectory)

    def _ranges_of(
        self, start: list[list[float]], trajectory: Trajectory
    ) -> tuple[list[int], list[int], list[float], list[float]]:
        """`_exact_ranges` of one trajectory from `start` [q, v, a]."""
        samples = _Samples(self.n, self._cycle_end)
        samples.add(start, trajectory, None)
        return self._exact_ranges([trajectory], samples)

    def _carried_outside(self, start: list[list[float]]) -> np.ndarray:
        """Mask (n,) of the degrees of freedom whose state `start` [q, v, a] passes a limit, on
        every trajectory within the acceleration and jerk limits, by more than PREFERRED_SLACK
        beyond the limit or beyond its own position where that already lies outside
        (`unavoidable_range`). A position within POSITION_SLACK outside a limit at rest is
        round-off a trajectory may start from; a velocity or acceleration toward the outside is not."""
        q, v, a = (np.array(x, dtype=np.float64) for x in start)
        low, high = unavoidable_range(q, v, a, self._a_max, self._j_max)
        below = low < np.minimum(q, self._q_min) - PREFERRED_SLACK
        return below | (high > np.maximum(q, self._q_max) + PREFERRED_SLACK)

    def _exact_ranges(
        self, trajectories: list[Trajectory], samples: "_Samples"
    ) -> tuple[list[int], list[int], list[float], list[float]]:
        """The exact position ranges of the degrees of freedom that could reach a limit within
        the first `samples.count` trajectories.

        `piece_range_bound` decides which could, from each trajectory's positions at
        SAMPLED_TIMES times (`samples`); only those get the exact range of their jerk profiles,
        all in one computation (every degree of freedom of every trajectory when
        `exact_everywhere`).

        Returns:
            cycles, dofs: the index in `trajectories` and the degree of freedom of each one
                checked, in order of trajectory, then degree of freedom.
            low, high: their exact ranges.
        """
        count, n = samples.count, self.n
        if self._exact_everywhere:
            columns = range(count * n)
        else:
            positions, a0, spread = samples.arrays()
            a_max, q_min, q_max = self._tiled(count)
            low, high = piece_range_bound(positions, spread, acceleration_bound(a0, a_max))
            inside = (low >= q_min) & (high <= q_max)
            if np.logical_and.reduce(inside):
                return _NONE_CHECKED
            columns = (~inside).nonzero()[0].tolist()
        cycles, dofs = [], []
        selection: list[tuple[Trajectory, list[int]]] = []
        previous = -1
        for column in columns:
            cycle, dof = divmod(column, n)
            if cycle != previous:
                group: list[int] = []
                selection.append((trajectories[cycle], group))
                previous = cycle
            group.append(dof)
            cycles.append(cycle)
            dofs.append(dof)
        low, high = position_ranges(selection)
        return cycles, dofs, low, high

    def _tiled(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """a_max, q_min and q_max (count n,) each, in the column layout of `count` trajectories
        (`piece_range_bound`, columns trajectory by trajectory)."""
        tiles = self._tiles.get(count)
        if tiles is None:
            tiles = self._tiles[count] = tuple(np.tile(x, count) for x in (self._a_max, self._q_min, self._q_max))
        return tiles

    def _first_outside(
        self, checked: tuple[list[int], list[int], list[float], list[float]], slack: float
    ) -> int | None:
        """The first trajectory (index from `_exact_ranges`, whose result is `checked`) whose exact
        range leaves the position limits by more than `slack` (rad or m), or None when all stay
        inside."""
        q_low, q_high = self._slack_limits[slack]
        for cycle, dof, low, high in zip(*checked):
            if not (low >= q_low[dof] and high <= q_high[dof]):
                return cycle
        return None

    def setpoints(self, plan: CyclePlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Servo-rate setpoints of one cycle at t = dt, 2 dt, ..., T.

        Returns:
            q, v, a: each (S, n), S = servo ticks per control cycle.
        """
        steps = self.spec.servo_steps_per_cycle
        samples = [plan.trajectory.at_time(i * self.spec.servo_period) for i in range(1, steps + 1)]
        q, v, a = (np.array(x) for x in zip(*samples))
        return q, v, a
