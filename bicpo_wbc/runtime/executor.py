"""Asynchronous chunk execution with inference delay, in closed loop with the MuJoCo servo.

Every `horizon` (s) control cycles a chunk is requested at cycle r. The chunk source sees the
state at r; meanwhile the outgoing commands keep executing for k cycles, and the new chunk,
mapped to joint targets from the rolled handoff state, takes over at cycle r + k:

    cycle r:      request; U = the next k queued commands (held last command if fewer)
                  handoff = rollout(h_r, U)                                     eq:roll_step
                  chunk = source(request); targets = mapper(chunk, q_{r+k}, u_{r+k-1}, u_{r+k-2})
    cycles r..r+k-1: the servo executes U
    cycle r + k:  the targets replace the queue; record (u_{r+k-2}, u_{r+k-1}, a_0), J_jump, J_trend
                  and the setpoint's lag behind u_{r+k-1}

Chunk alignment is explicit: a source whose chunks start at the request cycle ("request") has its
first k entries skipped at the handoff (naive asynchronous execution); a source that generates for
the handoff cycle ("handoff", BICPO-VLA) starts at a_0.

When the queue runs out before a new chunk takes over, or a source raises, returns garbage, or
the mapper rejects its chunk, the executor keeps the outgoing commands and then holds the last
safe command: the servo brakes to it within its limits. It never runs out of commands silently:
every such event is logged. Every command passes the servo's target check before it moves.
"""

from __future__ import annotations

import math
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Literal, Protocol

import numpy as np

from bicpo_wbc.runtime.costs import continuation_costs
from bicpo_wbc.runtime.handoff_merge import Merge, Replace
from bicpo_wbc.runtime.rollout import HandoffRollout, HandoffState
from controllers.interface import RobotInterface
from controllers.timing import ServoState

Alignment = Literal["request", "handoff"]


@dataclass(frozen=True)
class ChunkRequest:
    """What a chunk source sees at request cycle r.

    Attributes:
        cycle: r.
        delay: k, the cycles until the new chunk takes over.
        state: h_r, the servo setpoint state at r.
        outgoing: (k, n) the commands that execute meanwhile, u_r..u_{r+k-1}.
        handoff: the rolled handoff state at r + k.
        history: (m, n) the commands executed before r, oldest first (at most the executor's
            history window).
        queued: (q, n) every command still queued from the outgoing chunk at r (the first k of
            them are `outgoing` when q >= k); RTC guides toward them.
    """

    cycle: int
    delay: int
    state: ServoState
    outgoing: np.ndarray
    handoff: HandoffState
    history: np.ndarray
    queued: np.ndarray


class ChunkSource(Protocol):
    """Anything that produces chunks: a policy wrapper, a scripted expert, a replay."""

    alignment: Alignment

    def __call__(self, request: ChunkRequest) -> np.ndarray:
        """A chunk (H, d_a) in the source's action space."""


class ChunkMapper(Protocol):
    """Maps a chunk to joint targets from the handoff; the safety layer."""

    def __call__(
        self, chunk: np.ndarray, seed: np.ndarray, command: np.ndarray, previous: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """Joint targets (H, n) and whether the chunk is valid (every waypoint feasible), from the
        rolled handoff setpoint q_{r+k} (`seed`, n) or the last outgoing command u_{r+k-1}
        (`command`, n), which the mapper chooses (`ChunkIK.handoff_seed`); `previous` (n,) is
        u_{r+k-2}, so that the targets can continue the stream's step (`ChunkIK.handoff_step`)."""


class DelaySchedule(Protocol):
    def next_delay(self) -> int:
        """k for the next request, >= 1."""


@dataclass
class FixedDelay:
    """The same delay k for every request."""

    k: int

    def __post_init__(self):
        if self.k < 1:
            raise ValueError(f"delay k = {self.k}: must be >= 1")

    def next_delay(self) -> int:
        return self.k


@dataclass
class RandomDelay:
    """A delay drawn uniformly from `choices` for each request, with an explicit generator."""

    choices: tuple[int, ...]
    rng: np.random.Generator

    def __post_init__(self):
        if not self.choices or min(self.choices) < 1:
            raise ValueError(f"delay choices {self.choices}: need at least one, all >= 1")

    def next_delay(self) -> int:
        return int(self.rng.choice(self.choices))


@dataclass(frozen=True)
class HandoffRecord:
    """One handoff: the pair (u_{r+k-1}, a_0) and its costs (eq:preference_cost).

    Attributes:
        cycle: r + k, the cycle at which the new chunk took over.
        request_cycle: r.
        delay: k.
        before_last, last: (n,) u_{r+k-2} and u_{r+k-1}, the last two executed commands.
        first: (n,) a_0, the first command of the new chunk.
        jump, trend: J_jump and J_trend with the robot's channel scales.
        lag: ||q_{r+k} - u_{r+k-1}||_W^2, how far the servo's setpoint at the handoff lags the
            last command (rad^2, the same W): J_jump reads the commands, this reads the robot,
            so a stream of commands that runs away from the servo shows here.
    """

    cycle: int
    request_cycle: int
    delay: int
    before_last: np.ndarray
    last: np.ndarray
    first: np.ndarray
    jump: float
    trend: float
    lag: float


@dataclass(frozen=True)
class ExecutorEvent:
    """Something the executor did instead of the normal handoff (kind, cycle, detail)."""

    cycle: int
    kind: Literal["source_error", "invalid_chunk", "hold", "short_chunk"]
    detail: str


@dataclass
class ExecutionLog:
    """What one run executed.

    Attributes:
        commands: (cycles, n) the executed commands, one per control cycle.
        measured: (cycles, n) measured channel positions after each cycle.
        handoffs: one record per completed handoff.
        events: fallbacks taken (source errors, invalid chunks, holds).
        keep: None keeps everything; an int keeps only the last `keep` entries of each list
            (long deployments), while the counters below still cover the whole run.
        cycles, handoff_count: totals over the run.
        jump_sum, trend_sum: sums of J_jump and J_trend over every handoff.
    """

    keep: int | None = None
    commands: list | deque = field(default_factory=list)
    measured: list | deque = field(default_factory=list)
    handoffs: list | deque = field(default_factory=list)
    events: list | deque = field(default_factory=list)
    cycles: int = 0
    handoff_count: int = 0
    jump_sum: float = 0.0
    trend_sum: float = 0.0

    def __post_init__(self):
        if self.keep is not None:
            if self.keep < 1:
                raise ValueError(f"keep = {self.keep}: must be >= 1 or None")
            for name in ("commands", "measured", "handoffs", "events"):
                setattr(self, name, deque(getattr(self, name), maxlen=self.keep))

    def add_cycle(self, command: np.ndarray, measured: np.ndarray) -> None:
        self.commands.append(command)
        self.measured.append(measured)
        self.cycles += 1

    def add_handoff(self, record: "HandoffRecord") -> None:
        self.handoffs.append(record)
        self.handoff_count += 1
        self.jump_sum += record.jump
        self.trend_sum += record.trend

    def mean_costs(self) -> tuple[float, float]:
        """(mean J_jump, mean J_trend) over every handoff of the run; (0, 0) with none."""
        if not self.handoff_count:
            return 0.0, 0.0
        return self.jump_sum / self.handoff_count, self.trend_sum / self.handoff_count


@dataclass
class _Pending:
    """A request in flight: its rolled handoff and, once it arrives, the source's chunk.

    `assumed_delay` is the k the rollout used; the source's chunk starts at cycle
    `request_cycle` ("request" alignment) or `request_cycle + assumed_delay` ("handoff"
    alignment). Once accepted, `targets` (m, n) start at `handoff_cycle`.
    """

    request_cycle: int
    assumed_delay: int
    request: ChunkRequest
    future: Future | None = None
    targets: np.ndarray | None = None
    handoff_cycle: int | None = None


class AsyncExecutor:
    """Runs a chunk source on the servo with inference delay.

    Args:
        servo: the robot, a RobotInterface (the MuJoCo backend is MujocoServo); its current
            state is the start state.
        source: the chunk source.
        mapper: the safety layer from chunks to joint targets.
        delay: the delay schedule (FixedDelay, RandomDelay); in wall-clock mode, the delay the
            rollout assumes for a request (the measured one is what the servo consumed).
        horizon: s, control cycles between requests (>= 1).
        on_cycle: called after every executed cycle with the cycle index (to check a task
            predicate or record observations); a true return value ends the run there.
        merge: how the new targets join the queued ones at the handoff (bicpo_wbc.runtime.handoff_merge);
            default Replace.
        history_window: how many of the last executed commands a request carries.
    """

    def __init__(
        self,
        servo: RobotInterface,
        source: ChunkSource,
        mapper: ChunkMapper,
        delay: DelaySchedule,
        horizon: int,
        on_cycle: Callable[[int], bool | None] | None = None,
        merge: Merge | None = None,
        history_window: int = 64,
    ):
        if horizon < 1:
            raise ValueError(f"execution horizon s = {horizon}: must be >= 1")
        if source.alignment not in ("request", "handoff"):
            raise ValueError(f"chunk source alignment {source.alignment!r}: expected 'request' or 'handoff'")
        self.servo = servo
        self.robot = servo.robot
        self.source = source
        self.mapper = mapper
        self.delay = delay
        self.horizon = horizon
        self.on_cycle = on_cycle
        self.merge = Replace() if merge is None else merge
        self.history_window = history_window
        self.rollout = HandoffRollout(self.robot)
        self._scales = self.robot.spec.channel_scales

    def run(
        self, cycles: int, *, wallclock: bool = False, deadline: int | None = None, keep: int | None = None
    ) -> ExecutionLog:
        """Execute `cycles` control cycles from the servo's current state.

        Simulated delay (default): the source runs at the request cycle and its chunk takes over
        exactly k cycles later. Wall-clock mode: the loop keeps the control period in real time
        while the source runs in a background thread; the chunk takes over at the first cycle
        after it arrived and after r + k_assumed, skipping the entries that belong to cycles
        already executed. A request still running after `deadline` cycles (default: twice the
        horizon) is abandoned. The first request is at cycle 0; until its chunk takes over the
        robot holds its setpoint (logged). `keep` bounds what the log keeps (ExecutionLog).
        """
        log = ExecutionLog(keep=keep)
        queue: deque[np.ndarray] = deque()
        counts: deque[int] = deque()  # predictions averaged into each queued command
        pending: _Pending | None = None
        last = self.servo.state.command.copy()
        previous = last.copy()
        holding = False
        deadline = 2 * self.horizon if deadline is None else deadline
        period = self.robot.spec.control_period
        workers = ThreadPoolExecutor(max_workers=1) if wallclock else None
        start = time.perf_counter()
        try:
            for cycle in range(cycles):
                if pending is not None and wallclock:
                    pending = self._collect(pending, cycle, deadline, log)
                if pending is not None and pending.handoff_cycle == cycle:
                    queued = np.array(queue).reshape(-1, self.robot.spec.n)
                    merged, counts = self.merge(queued, np.array(counts, dtype=np.int64), pending.targets)
                    queue, counts = deque(merged), deque(counts)
                    self._record_handoff(log, pending, cycle, previous, last, queue[0])
                    pending = None
                if cycle % self.horizon == 0 and pending is None:
                    pending = self._request(cycle, queue, last, log, workers)
                if queue:
                    command = queue.popleft()
                    counts.popleft()
                    holding = False
                else:
                    command = last
                    if not holding:
                        log.events.append(ExecutorEvent(cycle, "hold", "no queued command: holding the last safe command"))
                    holding = True
                self.servo.execute(command)
                previous, last = last, command
                log.add_cycle(command, self.servo.measured_q())
                if self.on_cycle is not None and self.on_cycle(cycle):
                    break
                if wallclock:
                    time.sleep(max(0.0, start + (cycle + 1) * period - time.perf_counter()))
        finally:
            if workers is not None:
                workers.shutdown(wait=False, cancel_futures=True)
        return log

    def _chunk_start(self, pending: _Pending) -> int:
        """The cycle of the chunk's entry 0."""
        if self.source.alignment == "request":
            return pending.request_cycle
        return pending.request_cycle + pending.assumed_delay

    def _request(
        self, cycle: int, queue: deque, last: np.ndarray, log: ExecutionLog, workers: ThreadPoolExecutor | None
    ) -> _Pending | None:
        k = self.delay.next_delay()
        outgoing = np.array([queue[j] if j < len(queue) else last for j in range(k)])
        state = self.servo.state
        request = ChunkRequest(
            cycle=cycle,
            delay=k,
            state=state,
            outgoing=outgoing,
            handoff=self.rollout.roll(state, outgoing),
            history=np.array(list(log.commands)[-self.history_window :]).reshape(-1, self.robot.spec.n),
            queued=np.array(queue).reshape(-1, self.robot.spec.n),
        )
        pending = _Pending(request_cycle=cycle, assumed_delay=k, request=request)
        if workers is not None:
            pending.future = workers.submit(self.source, request)
            return pending
        try:
            chunk = self.source(request)
        except Exception as exc:  # a failing source must never stop the robot's servo loop
            log.events.append(ExecutorEvent(cycle, "source_error", f"{type(exc).__name__}: {exc}"))
            return None
        return self._accept(pending, chunk, cycle + k, log)

    def _collect(self, pending: _Pending, cycle: int, deadline: int, log: ExecutionLog) -> _Pending | None:
        """Wall-clock mode: take the source's chunk once it has arrived."""
        if pending.future is None:
            return pending
        if not pending.future.done():
            if cycle - pending.request_cycle > deadline:
                pending.future.cancel()
                log.events.append(
                    ExecutorEvent(cycle, "source_error", f"no chunk within the deadline of {deadline} cycles")
                )
                return None
            return pending
        future, pending.future = pending.future, None
        try:
            chunk = future.result()
        except Exception as exc:
            log.events.append(ExecutorEvent(cycle, "source_error", f"{type(exc).__name__}: {exc}"))
            return None
        return self._accept(pending, chunk, max(cycle, pending.request_cycle + pending.assumed_delay), log)

    def _accept(self, pending: _Pending, chunk, handoff_cycle: int, log: ExecutionLog) -> _Pending | None:
        """Check and map a chunk; the pending handoff, or None (logged) if it is unusable."""
        cycle = pending.request_cycle
        chunk = np.asarray(chunk, dtype=np.float64)
        if chunk.ndim != 2:
            log.events.append(ExecutorEvent(cycle, "source_error", f"chunk has shape {chunk.shape}, expected (H, d_a)"))
            return None
        skip = handoff_cycle - self._chunk_start(pending)
        if chunk.shape[0] <= skip:
            log.events.append(ExecutorEvent(cycle, "short_chunk", f"chunk of {chunk.shape[0]} entries, {skip} already due"))
            return None
        try:
            handoff = pending.request.handoff.handoff
            before_last = pending.request.handoff.before_last
            targets, valid = self.mapper(chunk[skip:], handoff.q, handoff.command, before_last)
        except ValueError as exc:
            log.events.append(ExecutorEvent(cycle, "invalid_chunk", f"{type(exc).__name__}: {exc}"))
            return None
        if not valid:
            log.events.append(ExecutorEvent(cycle, "invalid_chunk", "the safety layer marked the chunk invalid"))
            return None
        pending.targets = np.asarray(targets)  # entry 0 executes at the handoff cycle
        pending.handoff_cycle = handoff_cycle
        return pending

    def _record_handoff(
        self,
        log: ExecutionLog,
        pending: _Pending,
        cycle: int,
        before_last: np.ndarray,
        last: np.ndarray,
        first: np.ndarray,
    ) -> None:
        costs = continuation_costs(first, np.stack([before_last, last]), self._scales)
        lag = self.servo.state.q - last  # the setpoint at the handoff cycle, before a_0 executes
        log.add_handoff(
            HandoffRecord(
                cycle=cycle,
                request_cycle=pending.request_cycle,
                delay=cycle - pending.request_cycle,
                before_last=before_last.copy(),
                last=last.copy(),
                first=np.asarray(first).copy(),
                jump=float(costs.jump),
                trend=float(costs.trend),
                lag=float(lag @ (self._scales * lag)),
            )
        )


def delay_cycles(latency: float, control_period: float) -> int:
    """The delay k (>= 1) of an inference that took `latency` seconds: the number of commands
    the servo consumed meanwhile, ceil(latency / T)."""
    if not (math.isfinite(latency) and latency >= 0):
        raise ValueError(f"latency {latency} s must be finite and >= 0")
    return max(1, math.ceil(latency / control_period - 1e-9))
