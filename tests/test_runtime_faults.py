"""The runtime under faults, and a soak test: every command checked, nothing lost or repeated.

Every chunk passes the real safety layer (ChunkIK's joint-space mode) before it is queued, and
every command passes the servo's target check before it moves the robot.
"""

import linecache
import tracemalloc

import numpy as np
import pytest

from bicpo_wbc.runtime.executor import AsyncExecutor, FixedDelay
from controllers.ik import ChunkIK
from controllers.servo import MujocoServo


class FaultySource:
    """Joint-space chunks along a smooth reference; from request `fault_from` on, it fails."""

    alignment = "request"

    def __init__(self, robot, fault, fault_from, horizon_length=12):
        self.robot, self.fault, self.fault_from, self.H = robot, fault, fault_from, horizon_length
        self.calls = 0

    def reference(self, cycle):
        q = self.robot.spec.home.copy()
        q[:7] += 0.4 * np.sin(2 * np.pi * 0.2 * cycle * self.robot.spec.control_period)
        return q

    def __call__(self, request):
        self.calls += 1
        if self.calls > self.fault_from:
            if self.fault == "raise":
                raise RuntimeError("inference crashed")
            if self.fault == "nan":
                return np.full((self.H, self.robot.spec.n), np.nan)
            if self.fault == "shape":
                return np.zeros((self.H, 3))
            if self.fault == "slow":
                import time

                time.sleep(1.0)
        return np.array([self.reference(request.cycle + j) for j in range(self.H)])


@pytest.fixture(scope="module")
def joint_safety(panda):
    return ChunkIK(panda).mapper("joint")


def _run(panda, joint_safety, fault, cycles=60, wallclock=False):
    servo = MujocoServo(panda)
    servo.reset(panda.spec.home)
    states = []
    executor = AsyncExecutor(
        servo, FaultySource(panda, fault, fault_from=2), joint_safety, FixedDelay(2), horizon=6,
        on_cycle=lambda cycle: states.append(servo.state),
    )
    log = executor.run(cycles, wallclock=wallclock, deadline=4)
    return log, states


@pytest.mark.parametrize("fault", ["raise", "nan", "shape", "slow"])
def test_a_failing_inference_leaves_the_chunk_running_then_brakes_to_rest(panda, joint_safety, fault):
    spec = panda.spec
    log, states = _run(panda, joint_safety, fault, wallclock=(fault == "slow"))
    kinds = {e.kind for e in log.events}
    assert kinds & {"source_error", "invalid_chunk"}, log.events
    assert [h.cycle for h in log.handoffs] == [2, 8]  # the two good chunks took over; no other
    q = np.array([s.q for s in states])
    v = np.array([s.v for s in states])
    a = np.array([s.a for s in states])
    # within the limits throughout, and continuous (velocity and acceleration limits per cycle)
    assert np.all(q >= spec.position_min - 1e-9) and np.all(q <= spec.position_max + 1e-9)
    assert np.all(np.abs(v) <= spec.velocity_max * (1 + 1e-6))
    assert np.all(np.abs(a) <= spec.acceleration_max * (1 + 1e-6))
    assert np.all(np.abs(np.diff(v, axis=0)) <= spec.acceleration_max * spec.control_period * (1 + 1e-6))
    # the last good chunk (request 6, cycles 8..17) runs out; then the robot holds at rest
    hold = [e.cycle for e in log.events if e.kind == "hold" and e.cycle > 8]
    assert hold and hold[0] == 18
    np.testing.assert_allclose(v[-10:], 0.0, atol=1e-9)
    np.testing.assert_allclose(q[-1], log.commands[17], atol=1e-9)
    assert all(np.array_equal(c, log.commands[17]) for c in list(log.commands)[18:])


@pytest.mark.slow
def test_soak_thousands_of_handoffs_without_drift_growth_or_lost_cycles(panda, joint_safety):
    source = FaultySource(panda, fault=None, fault_from=10**9, horizon_length=4)
    servo = MujocoServo(panda)
    servo.reset(source.reference(0))
    snapshots = {}

    def measure(cycle):  # memory within one run: after 500 handoffs and at its end
        if cycle in (1000, 4999):
            snapshots[cycle] = tracemalloc.take_snapshot()

    executor = AsyncExecutor(servo, source, joint_safety, FixedDelay(1), horizon=2, on_cycle=measure)
    tracemalloc.start()
    log = executor.run(5000, keep=50)
    tracemalloc.stop()
    ignore = (tracemalloc.__file__, linecache.__file__)
    growth = sum(
        stat.size_diff
        for stat in snapshots[4999].compare_to(snapshots[1000], "filename")
        if stat.traceback[0].filename not in ignore
    )
    assert log.cycles == 5000 and log.handoff_count == 2500
    # Interpreter free lists and allocator pools may still fill a little (tens of kB); keeping one
    # small array per cycle (the smallest leak) would add more than 380 kB over these 4000 cycles.
    assert growth < 100_000, f"memory grew by {growth} bytes over 2000 handoffs"
    # no lost or duplicated command cycle: every kept command is the reference of its own cycle
    # (to the joint projection's 1e-6 convergence; one cycle of shift moves it by ~0.02 rad)
    kept = list(log.commands)
    for offset, command in enumerate(kept):
        np.testing.assert_allclose(command, source.reference(5000 - len(kept) + offset), atol=1e-5)
    assert all(h.cycle == h.request_cycle + 1 for h in log.handoffs)
    # no drift: the measured robot still tracks its setpoint after 250 s of simulated time
    assert np.abs(servo.measured_q() - servo.state.q).max() < 2e-3
    assert not [e for e in log.events if e.kind != "hold" or e.cycle != 0]
