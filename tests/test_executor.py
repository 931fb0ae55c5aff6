"""The asynchronous executor: alignment, delays, handoff records and fallbacks."""

import numpy as np
import pytest

from bicpo_wbc.runtime.executor import AsyncExecutor, FixedDelay, RandomDelay, delay_cycles
from controllers.servo import MujocoServo


class SineSource:
    """Joint-space chunks sampled from a smooth reference trajectory q(t) around home."""

    def __init__(self, robot, alignment, horizon_length=16, amplitude=0.3, fail_at=(), garbage_at=()):
        self.robot, self.alignment, self.H = robot, alignment, horizon_length
        self.amplitude, self.fail_at, self.garbage_at = amplitude, set(fail_at), set(garbage_at)
        self.requests = []

    def reference(self, cycle):
        spec = self.robot.spec
        t = cycle * spec.control_period
        q = spec.home.copy()
        q[:-1 if spec.n == 8 else spec.n] += self.amplitude * np.sin(2 * np.pi * 0.25 * t)
        return q

    def __call__(self, request):
        self.requests.append(request)
        if request.cycle in self.fail_at:
            raise RuntimeError("inference crashed")
        start = request.cycle if self.alignment == "request" else request.cycle + request.delay
        chunk = np.array([self.reference(start + j) for j in range(self.H)])
        if request.cycle in self.garbage_at:
            chunk[3, 2] = np.nan
        return chunk


class CheckedJointTargets:
    """Test double of the safety layer: rejects non-finite or out-of-limit joint chunks."""

    def __init__(self, robot):
        self.spec = robot.spec

    def __call__(self, chunk, seed, command, previous):
        if not np.all(np.isfinite(chunk)):
            raise ValueError("non-finite chunk")
        inside = np.all((chunk >= self.spec.position_min) & (chunk <= self.spec.position_max))
        return chunk, bool(inside)


def _executor(panda, source, k=4, horizon=8):
    servo = MujocoServo(panda)
    servo.reset(panda.spec.home)
    return AsyncExecutor(servo, source, CheckedJointTargets(panda), FixedDelay(k), horizon)


@pytest.mark.parametrize("alignment", ["request", "handoff"])
def test_handoffs_follow_the_reference_with_either_alignment(panda, alignment):
    source = SineSource(panda, alignment)
    log = _executor(panda, source).run(64)
    assert len(log.commands) == 64
    assert [h.cycle for h in log.handoffs] == [4, 12, 20, 28, 36, 44, 52, 60]
    assert all(h.delay == 4 for h in log.handoffs)
    # after the first handoff every command is the reference at its own cycle: aligned exactly
    for cycle in range(4, 64):
        np.testing.assert_allclose(log.commands[cycle], source.reference(cycle), atol=1e-12)
    # continuing a smooth reference: jump = one step of the reference, trend ~ 0
    later = log.handoffs[1:]
    assert max(h.trend for h in later) < 1e-3
    assert all(h.jump > 0 for h in later)
    # the robot held still until the first chunk took over, and said so
    assert [e.kind for e in log.events] == ["hold"]


def test_the_rollout_sees_the_commands_that_then_execute(panda):
    source = SineSource(panda, "handoff")
    log = _executor(panda, source, k=3, horizon=5).run(40)
    for request in source.requests[1:]:
        executed = np.array(log.commands[request.cycle : request.cycle + request.delay])
        np.testing.assert_array_equal(request.outgoing, executed)
        assert request.history.shape == (request.cycle, panda.spec.n)


class RecordingMapper(CheckedJointTargets):
    """CheckedJointTargets that records what it was called with."""

    def __init__(self, robot):
        super().__init__(robot)
        self.calls = []

    def __call__(self, chunk, seed, command, previous):
        self.calls.append((seed.copy(), command.copy(), previous.copy()))
        return super().__call__(chunk, seed, command, previous)


@pytest.mark.parametrize("k", [1, 3])
def test_the_mapper_gets_the_last_two_commands_and_the_lag_is_recorded(panda, k):
    """The mapper receives u_{r+k-1} and u_{r+k-2} (the step the stream continues); each handoff
    records how far the servo's setpoint lagged u_{r+k-1}, ||q_{r+k} - u_{r+k-1}||_W^2."""
    servo = MujocoServo(panda)
    servo.reset(panda.spec.home)
    mapper = RecordingMapper(panda)
    setpoints = []
    executor = AsyncExecutor(servo, SineSource(panda, "handoff"), mapper, FixedDelay(k), 8,
                             on_cycle=lambda cycle: setpoints.append(servo.state.q.copy()))  # fmt: skip
    log = executor.run(40)
    assert len(mapper.calls) == len(log.handoffs) == 5
    w = panda.spec.channel_scales
    for (seed, command, previous), handoff in zip(mapper.calls, log.handoffs):
        np.testing.assert_array_equal(command, handoff.last)
        np.testing.assert_array_equal(previous, handoff.before_last)
        lag = setpoints[handoff.cycle - 1] - handoff.last
        assert handoff.lag == pytest.approx(float(np.sum(w * lag**2)), rel=1e-12, abs=1e-15)


def test_a_failing_source_keeps_the_outgoing_chunk_then_holds(panda):
    source = SineSource(panda, "handoff", horizon_length=12, fail_at={8})
    log = _executor(panda, source, k=2, horizon=8).run(40)
    kinds = [(e.cycle, e.kind) for e in log.events]
    assert (8, "source_error") in kinds
    # chunk from request 0 covers cycles 2..13; then the robot holds until request 16 lands at 18
    assert (14, "hold") in kinds
    np.testing.assert_array_equal(log.commands[14], log.commands[13])
    assert [h.cycle for h in log.handoffs] == [2, 18, 26, 34]
    steps = np.abs(np.diff(np.array(log.measured), axis=0))
    assert np.all(steps <= panda.spec.velocity_max * panda.spec.control_period + 1e-3)


def test_garbage_chunks_are_rejected_and_never_sent(panda):
    source = SineSource(panda, "request", garbage_at={8})
    log = _executor(panda, source, k=2, horizon=8).run(24)
    assert (8, "invalid_chunk") in [(e.cycle, e.kind) for e in log.events]
    assert all(np.all(np.isfinite(c)) for c in log.commands)
    assert 10 not in [h.cycle for h in log.handoffs]


def test_random_delays_come_from_the_set(panda):
    source = SineSource(panda, "handoff")
    servo = MujocoServo(panda)
    servo.reset(panda.spec.home)
    delay = RandomDelay((3, 4, 5), np.random.default_rng(0))
    log = AsyncExecutor(servo, source, CheckedJointTargets(panda), delay, horizon=8).run(80)
    delays = [h.delay for h in log.handoffs]
    assert set(delays) <= {3, 4, 5} and len(set(delays)) > 1
    assert all(h.cycle == h.request_cycle + h.delay for h in log.handoffs)


def test_delay_cycles_counts_the_commands_consumed():
    assert delay_cycles(0.0, 0.05) == 1
    assert delay_cycles(0.05, 0.05) == 1
    assert delay_cycles(0.051, 0.05) == 2
    assert delay_cycles(0.2, 0.05) == 4
    with pytest.raises(ValueError):
        delay_cycles(float("nan"), 0.05)
    with pytest.raises(ValueError):
        FixedDelay(0)


class SlowSource(SineSource):
    """Takes `latency` seconds of wall-clock time per chunk."""

    def __init__(self, robot, latency, **kwargs):
        super().__init__(robot, "request", **kwargs)
        self.latency = latency

    def __call__(self, request):
        import time

        time.sleep(self.latency)
        return super().__call__(request)


def test_wallclock_mode_keeps_the_period_and_measures_the_delay(panda):
    import time

    period = panda.spec.control_period
    source = SlowSource(panda, latency=2.4 * period, horizon_length=20)
    executor = _executor(panda, source, k=1, horizon=8)
    start = time.perf_counter()
    log = executor.run(32, wallclock=True)
    elapsed = time.perf_counter() - start
    assert len(log.commands) == 32
    assert elapsed == pytest.approx(32 * period, rel=0.15)
    delays = [h.delay for h in log.handoffs]
    assert len(delays) == 4 and all(d == 3 for d in delays)  # 2.4 periods -> the 3rd cycle
    # request-aligned chunks skip what was consumed: every command is the reference of its cycle
    for cycle in range(3, 32):
        np.testing.assert_allclose(log.commands[cycle], source.reference(cycle), atol=1e-12)


def test_wallclock_mode_abandons_a_request_past_its_deadline(panda):
    period = panda.spec.control_period
    source = SlowSource(panda, latency=6 * period, horizon_length=20)
    log = _executor(panda, source, k=1, horizon=8).run(12, wallclock=True, deadline=3)
    assert any(e.kind == "source_error" and "deadline" in e.detail for e in log.events)
    assert log.handoffs == []
    assert all(np.array_equal(c, panda.spec.home) for c in log.commands)  # held still throughout


def test_merge_strategies_by_hand():
    from bicpo_wbc.runtime.handoff_merge import Blend, Replace, TemporalEnsemble

    queued = np.array([[1.0], [1.0], [1.0]])
    new = np.array([[0.0], [0.0], [0.0], [0.0]])
    ones = np.ones(3, dtype=np.int64)
    merged, counts = Replace()(queued, ones, new)
    np.testing.assert_array_equal(merged, new)
    merged, _ = Blend(0.3)(queued, ones, new)
    np.testing.assert_allclose(merged[:, 0], [0.3, 0.3, 0.3, 0.0])
    # ensemble, m = ln 2: one older prediction weighs 1, the new one exp(-m * 1) = 0.5
    ensemble = TemporalEnsemble(decay=np.log(2.0))
    merged, counts = ensemble(queued, ones, new)
    np.testing.assert_allclose(merged[:, 0], [2 / 3, 2 / 3, 2 / 3, 0.0])
    np.testing.assert_array_equal(counts, [2, 2, 2, 1])
    # a third prediction: old weights 1 + 0.5, new 0.25
    merged, counts = ensemble(np.full((2, 1), 2 / 3), counts[:2], np.ones((2, 1)))
    np.testing.assert_allclose(merged[:, 0], (1.5 * 2 / 3 + 0.25) / 1.75)
    with pytest.raises(ValueError):
        Blend(1.5)


def test_blending_executes_the_convex_mix_over_the_overlap(panda):
    from bicpo_wbc.runtime.handoff_merge import Blend

    source = SineSource(panda, "request", horizon_length=16)
    servo = MujocoServo(panda)
    servo.reset(panda.spec.home)
    executor = AsyncExecutor(servo, source, CheckedJointTargets(panda), FixedDelay(2), 8, merge=Blend(0.3))
    log = executor.run(24)
    # request 8's chunk lands at 10 while request 0's chunk still had cycles 10..15 queued:
    # both predict the same reference, so the blend equals it
    for cycle in range(2, 24):
        np.testing.assert_allclose(log.commands[cycle], source.reference(cycle), atol=1e-12)


class OffsetSource(SineSource):
    """Each request's chunk is the reference shifted by 0.01 rad per request: chunks disagree."""

    def __call__(self, request):
        chunk = super().__call__(request)
        chunk[:, :7] += 0.01 * (len(self.requests) - 1)
        return chunk


def test_blending_mixes_disagreeing_chunks_over_the_overlap_only(panda):
    from bicpo_wbc.runtime.handoff_merge import Blend

    source = OffsetSource(panda, "request", horizon_length=16)
    servo = MujocoServo(panda)
    servo.reset(panda.spec.home)
    log = AsyncExecutor(servo, source, CheckedJointTargets(panda), FixedDelay(2), 8, merge=Blend(0.3)).run(24)
    joint = 0
    # cycles 10..15: chunk 0 (offset 0) still queued, chunk 1 (offset 0.01) arrives -> 0.007
    for cycle in range(10, 16):
        assert log.commands[cycle][joint] - source.reference(cycle)[joint] == pytest.approx(0.007)
    # cycles 16, 17: past chunk 0's end, chunk 1 alone
    for cycle in (16, 17):
        assert log.commands[cycle][joint] - source.reference(cycle)[joint] == pytest.approx(0.01)


def test_on_cycle_can_end_the_run(panda):
    source = SineSource(panda, "handoff")
    servo = MujocoServo(panda)
    servo.reset(panda.spec.home)
    seen = []
    executor = AsyncExecutor(servo, source, CheckedJointTargets(panda), FixedDelay(2), 8,
                             on_cycle=lambda cycle: seen.append(cycle) or cycle == 11)  # fmt: skip
    log = executor.run(100)
    assert seen == list(range(12)) and log.cycles == 12 and len(log.commands) == 12
    assert servo.data.time == pytest.approx(12 * panda.spec.control_period)
