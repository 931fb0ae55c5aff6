"""The position range of Ruckig trajectories against dense sampling: the exact range contains every
sample, and where the cheap bound keeps a degree of freedom inside a limit, no sample crosses it.

The trajectories are raw Ruckig output (not filtered by JointTiming), from states near the
limits, moving toward them at any speed up to v_max and any acceleration up to a_max (some at
both, which Ruckig meets with a braking pre-phase), toward targets on or near the limits, with
each of JointTiming's three attempts (stream velocity synchronized, at rest, at rest
unsynchronized): overshooting trajectories included.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from ruckig import InputParameter, Ruckig, Synchronization, Trajectory

from controllers.extrema import (
    A_SLACK,
    acceleration_bound,
    piece_range_bound,
    position_range_bound,
    position_ranges,
    trajectory_position_range,
    unavoidable_range,
)
from controllers.timing import JointTiming, _Samples

#: Dense samples per trajectory.
SAMPLES = 1500


def _raw_trajectory(spec, rng, gap, speed, accel, target_gap, upper, attempt, extreme):
    """A Ruckig trajectory from a state near a limit, and that state (q, v, a), each (n,)."""
    q_min, q_max = spec.position_min, spec.position_max
    direction = 1.0 if upper else -1.0
    limit = q_max if upper else q_min
    width = q_max - q_min
    q = np.clip(limit - direction * gap * width * rng.uniform(0.2, 1.0, spec.n), q_min, q_max)
    v = direction * speed * spec.velocity_max * rng.uniform(0.5, 1.0, spec.n)
    a = accel * spec.acceleration_max * rng.uniform(-1.0, 1.0, spec.n)
    if extreme:  # at both limits at once: Ruckig's braking pre-phase
        v = direction * spec.velocity_max
        a = direction * spec.acceleration_max
    target = np.clip(limit - direction * target_gap * width * rng.uniform(0.0, 1.0, spec.n), q_min, q_max)
    timing = JointTiming(spec)
    previous = np.clip(target - direction * spec.velocity_max * spec.control_period, q_min, q_max)
    stream = timing.stream_velocity(previous, target)
    otg, inp, trajectory = Ruckig(spec.n), InputParameter(spec.n), Trajectory(spec.n)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = spec.velocity_max, spec.acceleration_max, spec.jerk_max
    inp.minimum_duration = spec.control_period
    inp.current_position, inp.current_velocity, inp.current_acceleration = q, v, a
    inp.target_position, inp.target_acceleration = target, np.zeros(spec.n)
    inp.target_velocity = stream if attempt == 0 else np.zeros(spec.n)
    inp.synchronization = Synchronization.No if attempt == 2 else Synchronization.Time
    otg.calculate(inp, trajectory)
    return trajectory, (q, v, a)


def _dense(trajectory: Trajectory) -> np.ndarray:
    """Positions (SAMPLES, n) at evenly spaced times over the whole trajectory."""
    return np.array([trajectory.at_time(t)[0] for t in np.linspace(0.0, trajectory.duration, SAMPLES)])


def _bounds(trajectory: Trajectory, spec) -> list[tuple[np.ndarray, np.ndarray]]:
    """The bounds (low, high), each (n,), that JointTiming computes for `trajectory` (`_Samples`,
    `piece_range_bound`): as run_checked samples it (with the position at the cycle's end) and as
    a single plan does (without)."""
    cycle_end = JointTiming(spec)._cycle_end
    bounds = []
    for at_cycle_end in (trajectory.at_time(cycle_end)[0], None):
        samples = _Samples(spec.n, cycle_end)
        samples.add([list(x) for x in trajectory.at_time(0.0)], trajectory, at_cycle_end)
        positions, a0, spread = samples.arrays()
        bounds.append(piece_range_bound(positions, spread, acceleration_bound(a0, spec.acceleration_max)))
    return bounds


near_limit_states = dict(
    seed=st.integers(0, 2**32 - 1),
    gap=st.floats(0.0, 0.05),
    speed=st.floats(0.0, 1.0),
    accel=st.floats(0.0, 1.0),
    target_gap=st.floats(0.0, 0.05),
    upper=st.booleans(),
    attempt=st.integers(0, 2),
    extreme=st.booleans(),
)


@settings(max_examples=150, deadline=None)
@given(**near_limit_states)
def test_range_and_bound_against_dense_samples(robot, seed, gap, speed, accel, target_gap, upper, attempt, extreme):
    spec = robot.spec
    trajectory, _ = _raw_trajectory(
        spec, np.random.default_rng(seed), gap, speed, accel, target_gap, upper, attempt, extreme
    )
    dense = _dense(trajectory)
    low, high = trajectory_position_range(trajectory)
    # the exact range contains every sample
    assert np.all(dense >= low - 1e-9) and np.all(dense <= high + 1e-9)
    above = dense > spec.position_max + 1e-12
    below = dense < spec.position_min - 1e-12
    for bound_low, bound_high in _bounds(trajectory, spec):
        # the bound contains the exact range (round-off aside) ...
        assert np.all(bound_low <= low + 1e-12) and np.all(high <= bound_high + 1e-12)
        # ... so where it keeps a degree of freedom inside a limit, no sample crosses that limit
        assert not np.any(above[:, bound_high <= spec.position_max])
        assert not np.any(below[:, bound_low >= spec.position_min])


def _phases(profile) -> list[tuple[float, float, float, float, float]]:
    """(p0, v0, a0, jerk, duration) of every phase of a Ruckig profile: its seven phases, then
    the braking pre-phases that last."""
    phases = list(zip(profile.p[:7], profile.v[:7], profile.a[:7], profile.j, profile.t))
    brake = profile.brake
    if brake.duration > 0.0:
        phases += [x for x in zip(brake.p, brake.v, brake.a, brake.j, brake.t) if x[4] > 0.0]
    return phases


@settings(max_examples=100, deadline=None)
@given(**near_limit_states)
def test_profiles_keep_the_acceleration_bound(robot, seed, gap, speed, accel, target_gap, upper, attempt, extreme):
    """The bound's premise, read off the jerk profiles: |a| <= max(a_max, |a0|) (1 + A_SLACK) at
    every phase boundary (a is linear within a phase)."""
    spec = robot.spec
    trajectory, (_, _, a0) = _raw_trajectory(
        spec, np.random.default_rng(seed), gap, speed, accel, target_gap, upper, attempt, extreme
    )
    bound = acceleration_bound(a0, spec.acceleration_max)
    for dof, profile in enumerate(trajectory.profiles[0]):
        for _, _, start, jerk, duration in _phases(profile):
            assert abs(start) <= bound[dof] and abs(start + jerk * duration) <= bound[dof]


def _reference_range(trajectory: Trajectory, dofs) -> tuple[list[float], list[float]]:
    """The exact range another way: every candidate time of every phase gathered first (both
    ends, the zeros of the velocity), those inside the phase evaluated, then min and max."""
    lows, highs = [], []
    for dof in dofs:
        values = []
        for p0, v0, a0, jerk, duration in _phases(trajectory.profiles[0][dof]):
            times = [0.0, duration]
            if abs(jerk) > 1e-12:
                discriminant = a0 * a0 - 2.0 * jerk * v0
                if discriminant >= 0.0:
                    root = math.sqrt(discriminant)
                    times += [(-a0 + root) / jerk, (-a0 - root) / jerk]
            elif abs(a0) > 1e-12:
                times.append(-v0 / a0)
            values += [p0 + t * (v0 + t * (a0 / 2.0 + t * jerk / 6.0)) for t in times if 0.0 <= t <= duration]
        lows.append(min(values))
        highs.append(max(values))
    return lows, highs


@settings(max_examples=60, deadline=None)
@given(**near_limit_states)
def test_ranges_equal_the_reference_in_any_selection(robot, seed, gap, speed, accel, target_gap, upper, attempt, extreme):
    """Bit for bit, over several trajectories and degrees of freedom at once, in any selection."""
    spec = robot.spec
    rng = np.random.default_rng(seed)
    trajectories = [
        _raw_trajectory(spec, rng, gap, speed, accel, target_gap, upper, attempt, extreme)[0] for _ in range(2)
    ]
    selection = [(trajectories[0], [spec.n - 1, 0]), (trajectories[1], range(spec.n))]
    low, high = position_ranges(selection)
    reference = [_reference_range(trajectory, dofs) for trajectory, dofs in selection]
    np.testing.assert_array_equal(low, reference[0][0] + reference[1][0])
    np.testing.assert_array_equal(high, reference[0][1] + reference[1][1])
    single_low, single_high = trajectory_position_range(trajectories[1])
    np.testing.assert_array_equal(low[2:], single_low)
    np.testing.assert_array_equal(high[2:], single_high)


class _Profile:
    """A stand-in for a Ruckig profile without braking pre-phase: from `start`, moving at
    `velocity` for 1 s, then six phases of zero length."""

    def __init__(self, velocity: float, start: float = 0.0):
        self.p, self.v, self.a = [start] + [start + velocity] * 7, [velocity] * 8, [0.0] * 8
        self.j, self.t = [0.0] * 7, [1.0] + [0.0] * 6
        self.brake = type("Brake", (), {"duration": 0.0})()


def test_a_motion_that_is_not_finite_passes_no_limit_check():
    """A NaN in a phase that lasts, or at the start of one that does not, gives (NaN, NaN); an
    infinite velocity an infinite range; the finite profile its range."""
    zero_length_nan = _Profile(1.0)
    zero_length_nan.p[3] = math.nan
    profiles = [_Profile(1.0), _Profile(math.nan), _Profile(1.0, start=math.nan), zero_length_nan, _Profile(math.inf)]
    trajectory = type("Trajectory", (), {"profiles": [profiles]})()
    low, high = position_ranges([(trajectory, range(len(profiles)))])
    assert (low[0], high[0]) == (0.0, 1.0)
    assert all(math.isnan(low[i]) and math.isnan(high[i]) for i in (1, 2, 3))
    assert high[4] == math.inf


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_the_bound_is_reached_by_a_motion_within_the_acceleration_bound(sign):
    """p(t) = sign (v0 t - A t^2 / 2) with v0 = A h / 2 is back at its start after each piece of
    duration h and peaks at A h^2 / 8 halfway: the bound of each piece, so no smaller one holds
    from these samples. Three pieces, each degree of freedom with its own bound and step."""
    accel, step = np.array([[10.0, 2.0]]), np.array([0.1])
    samples = np.zeros((1, 4, 2))  # (1, S + 1, n): every sample at 0
    low, high = position_range_bound(sign * samples, step, accel)
    peak = accel[0] * step[0] ** 2 / 8
    t = np.linspace(0.0, step[0], 1001)[:, None]
    motion = sign * (accel[0] * step[0] / 2 * t - accel[0] * t**2 / 2)
    np.testing.assert_allclose(motion.max(axis=0) if sign > 0 else -motion.min(axis=0), peak, rtol=1e-12)
    np.testing.assert_allclose(high[0], peak, rtol=1e-12)
    np.testing.assert_allclose(low[0], -peak, rtol=1e-12)
    # a sample above the others raises the bound by its own height only
    samples[0, 2, 1] = 0.5
    low, high = position_range_bound(samples, step, accel)
    np.testing.assert_allclose(high[0], peak + [0.0, 0.5], rtol=1e-12)
    np.testing.assert_allclose(low[0], -peak, rtol=1e-12)


def test_unavoidable_range_closed_forms(panda):
    """At rest with an acceleration a0 that reverses without reaching a_max: the state passes its
    position by 2 |a0|^3 / (3 j^2) the way a0 points. Moving at v0 without acceleration, fast
    enough to reach a_max while braking: the jerk-limited braking distance v0^2 / (2 a_max) +
    |v0| a_max / (2 j) - a_max^3 / (24 j^2) (`JointTiming.stream_velocity` caps the speed by it
    without the last term, a little more cautiously). Moving away from a side with an
    acceleration that does not turn it back: that side stays at q."""
    spec = panda.spec
    a_max, j_max = spec.acceleration_max, spec.jerk_max
    q = spec.home
    zeros = np.zeros(spec.n)
    for sign in (1.0, -1.0):
        a0 = sign * 0.4 * a_max
        low, high = unavoidable_range(q, zeros, a0, a_max, j_max)
        reach = 2 * np.abs(a0) ** 3 / (3 * j_max**2)
        np.testing.assert_allclose((high - q) if sign > 0 else (q - low), reach, rtol=1e-9)
        assert np.all((low if sign > 0 else high) == q)
        v0 = sign * 0.8 * spec.velocity_max
        assert np.all(np.abs(v0) > a_max**2 / (2 * j_max))
        low, high = unavoidable_range(q, v0, zeros, a_max, j_max)
        cap = a_max * (1 + A_SLACK)  # the acceleration bound Ruckig's trajectories keep
        braking = v0**2 / (2 * cap) + np.abs(v0) * cap / (2 * j_max) - cap**3 / (24 * j_max**2)
        np.testing.assert_allclose((high - q) if sign > 0 else (q - low), braking, rtol=1e-12)
        assert np.all((low if sign > 0 else high) == q)


@settings(max_examples=100, deadline=None)
@given(**near_limit_states)
def test_every_trajectory_covers_the_unavoidable_range(
    robot, seed, gap, speed, accel, target_gap, upper, attempt, extreme
):
    """Whatever its target and attempt, a Ruckig trajectory from a state reaches at least down to
    the low and up to the high end of its `unavoidable_range` (exact ranges, round-off aside)."""
    spec = robot.spec
    trajectory, (q, v, a) = _raw_trajectory(
        spec, np.random.default_rng(seed), gap, speed, accel, target_gap, upper, attempt, extreme
    )
    low, high = trajectory_position_range(trajectory)
    forced_low, forced_high = unavoidable_range(q, v, a, spec.acceleration_max, spec.jerk_max)
    assert np.all(forced_low <= q) and np.all(q <= forced_high)
    assert np.all(low <= forced_low + 1e-12) and np.all(forced_high <= high + 1e-12)


def test_ruckig_reaches_the_unavoidable_range_from_rest(robot):
    """From rest with a random acceleration, Ruckig's trajectory back to the start passes it by
    exactly the unavoidable amount (the bound is tight)."""
    spec = robot.spec
    rng = np.random.default_rng(3)
    otg, inp, trajectory = Ruckig(spec.n), InputParameter(spec.n), Trajectory(spec.n)
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = spec.velocity_max, spec.acceleration_max, spec.jerk_max
    inp.synchronization = Synchronization.No
    for _ in range(20):
        q = robot.random_configuration(rng, margin=0.1)
        a = rng.uniform(0.2, 1.0, spec.n) * rng.choice([-1.0, 1.0], spec.n) * spec.acceleration_max
        inp.current_position, inp.current_velocity, inp.current_acceleration = q, np.zeros(spec.n), a
        inp.target_position, inp.target_velocity, inp.target_acceleration = q, np.zeros(spec.n), np.zeros(spec.n)
        otg.calculate(inp, trajectory)
        low, high = trajectory_position_range(trajectory)
        forced_low, forced_high = unavoidable_range(q, np.zeros(spec.n), a, spec.acceleration_max, spec.jerk_max)
        reached = np.where(a < 0, q - low, high - q)
        np.testing.assert_allclose(reached, np.where(a < 0, q - forced_low, forced_high - q), rtol=1e-6)
