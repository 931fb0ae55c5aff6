"""Ruckig timing: targets are checked, setpoints respect every limit, the trajectory ends where
the cycle's end state says."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.errors import InvalidStateError, InvalidTargetError, TrajectoryError
from controllers.extrema import acceleration_bound, piece_range_bound
from controllers.timing import _SYNCHRONIZED, _UNSYNCHRONIZED, POSITION_SLACK, JointTiming, ServoState, _Samples
from ruckig import RuckigError, Trajectory


@pytest.fixture(scope="module")
def timing(panda):
    return JointTiming(panda.spec)


def _limits(spec):
    return spec.position_min, spec.position_max, spec.velocity_max, spec.acceleration_max, spec.jerk_max


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), reach=st.floats(0.0, 3.0))
def test_setpoints_stay_within_all_limits(timing, panda, seed, reach):
    """From moving states, toward random targets up to `reach` control periods of travel."""
    rng = np.random.default_rng(seed)
    spec = panda.spec
    q_min, q_max, v_max, a_max, j_max = _limits(spec)
    q = panda.random_configuration(rng, margin=0.2)
    state = ServoState(q=q, v=rng.uniform(-0.3, 0.3, spec.n) * v_max, a=np.zeros(spec.n), command=q)
    for _ in range(3):
        target = np.clip(state.q + rng.uniform(-1, 1, spec.n) * v_max * spec.control_period * reach, q_min, q_max)
        plan = timing.plan(state, target)
        q_ref, v_ref, a_ref = timing.setpoints(plan)
        assert np.all(q_ref >= q_min - 1e-9) and np.all(q_ref <= q_max + 1e-9)
        assert np.all(np.abs(v_ref) <= v_max * (1 + 1e-6))
        assert np.all(np.abs(a_ref) <= a_max * (1 + 1e-6))
        # jerk: acceleration changes by at most j_max dt per tick
        a_all = np.vstack([state.a, a_ref])
        assert np.all(np.abs(np.diff(a_all, axis=0)) <= j_max * spec.servo_period * (1 + 1e-6))
        end = plan.end_state()
        np.testing.assert_array_equal(end.q, q_ref[-1])
        np.testing.assert_array_equal(end.v, v_ref[-1])
        np.testing.assert_array_equal(end.command, target)
        state = end


def test_a_held_target_is_reached_at_rest(timing, panda):
    """A target held for several cycles (zero stream velocity after the first) ends at rest on it."""
    spec = panda.spec
    state = ServoState.at_rest(spec.home)
    target = spec.home + 0.01
    target[-1] = spec.home[-1] - 0.001
    for _ in range(4):
        state = timing.step(state, target)
    end = state
    np.testing.assert_allclose(end.q, target, atol=1e-12)
    np.testing.assert_allclose(end.v, 0.0, atol=1e-12)


def test_stream_velocity_follows_the_command_stream_and_brakes_before_limits(timing, panda):
    spec = panda.spec
    previous = spec.home.copy()
    previous[-1] = 0.02
    target = previous + 0.002
    np.testing.assert_allclose(timing.stream_velocity(previous, target), 0.002 / spec.control_period)
    # heading into joint 1's upper limit from 1 mrad away: barely any speed is brakeable
    target = spec.home.copy()
    target[0] = spec.position_max[0] - 1e-3
    previous = target - 0.1
    v = timing.stream_velocity(previous, target)
    a, j = spec.acceleration_max[0], spec.jerk_max[0]
    assert v[0] > 0
    assert v[0] ** 2 / (2 * a) + v[0] * a / (2 * j) <= 1e-3 + 1e-12


def test_streamed_targets_keep_the_robot_moving(timing, panda):
    """A constant-velocity stream of targets is tracked at that velocity, not stop-and-go."""
    spec = panda.spec
    state = ServoState.at_rest(spec.home)
    speed = np.r_[np.full(7, 0.5), 0.0]
    for j in range(1, 30):
        state = timing.step(state, spec.home + speed * spec.control_period * j)
    plan = timing.plan(state, spec.home + speed * spec.control_period * 30)
    _, v_ref, _ = timing.setpoints(plan)
    np.testing.assert_allclose(v_ref[:, :7], 0.5, atol=1e-6)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda t: t[:5], r"shape \(5,\)"),
        (lambda t: np.where(np.arange(8) == 2, np.nan, t), "non-finite at channels \\['joint3'\\]"),
        (lambda t: np.where(np.arange(8) == 0, 3.0, t), r"joint1=3.0 not in \[-2.8973, 2.8973\] \(1.0e-01 above\)"),
        (lambda t: np.where(np.arange(8) == 7, 0.05, t), "gripper=0.05 not in"),
    ],
)
def test_bad_targets_are_rejected_and_never_planned(timing, panda, change, message):
    with pytest.raises(InvalidTargetError, match=message):
        timing.plan(ServoState.at_rest(panda.spec.home), change(panda.spec.home.copy()))


def test_bad_states_are_rejected(timing, panda):
    state = ServoState.at_rest(panda.spec.home)
    fast = ServoState(q=state.q, v=np.full(8, 10.0), a=state.a, command=state.command)
    with pytest.raises(InvalidStateError, match="state.v exceeds"):
        timing.check_state(fast)
    with pytest.raises(InvalidStateError, match="state.q has shape"):
        timing.check_state(ServoState(q=state.q[:3], v=state.v, a=state.a, command=state.command))


def test_a_gripper_resting_on_its_limit_is_planned_despite_ruckig_round_off(timing, panda):
    """A servo state recorded in a correction episode: the gripper 1e-15 m below its open limit,
    at -1e-12 m/s, commanded to the limit. Ruckig's profile for that vanishing move overshoots
    the limit by 1.03e-9 m, round-off that POSITION_SLACK must absorb (else planning raises
    TrajectoryError)."""
    q = np.array([-0.1075580958975701, 0.27406641640101403, -0.10863784143746988, -2.3075499533872454,
                  0.05220793186820999, 2.578153798050985, 0.7915089972722953, 0.03999999999999906])  # fmt: skip
    v = np.array([-0.04821016043111742, 0.2955083378253648, 0.013844155215097282, 0.12468081101252947,
                  0.05605548861602648, 0.09510864699364292, -0.07478369920690454, -1.0510003528649046e-12])  # fmt: skip
    a = np.zeros(8)
    a[1] = -7.5
    target = np.array([-0.10550633841217914, 0.2895631284491902, -0.10576107542606686, -2.3006778892668054,
                       0.05332805481635672, 2.5853978934398074, 0.7929259959433349, 0.04])  # fmt: skip
    spec = panda.spec
    plan = timing.plan(ServoState(q=q, v=v, a=a, command=q), target)
    q_ref, _, _ = timing.setpoints(plan)
    assert np.all(q_ref >= spec.position_min - POSITION_SLACK) and np.all(q_ref <= spec.position_max + POSITION_SLACK)
    assert POSITION_SLACK <= 1e-6  # round-off, far below any joint encoder's resolution
    # the next cycle starts there, at rest past the limit by that round-off: planned too (a state
    # is refused only where its own motion carries it further out)
    end = plan.end_state()
    assert 0.0 < end.q[7] - spec.position_max[7] < POSITION_SLACK and abs(end.v[7]) < 1e-15
    following = timing.plan(end, target)
    assert np.all(timing.setpoints(following)[0] <= spec.position_max + POSITION_SLACK)


def test_ruckig_failures_raise_trajectory_error(aloha):
    """A state at the lower limits, at rest, accelerating at random (some out of the limits),
    toward targets a few nanoradians inside: for the first attempt Ruckig finds no time-optimal
    profile for dof 7 and raises its own RuckigError; the cautious attempts are planned, and the
    state's outward acceleration carries it past the limits whatever the target, which
    JointTiming reports as TrajectoryError, in `plan` and in `run_checked` alike."""
    spec = aloha.spec
    width = spec.position_max - spec.position_min
    rng = np.random.default_rng(1223058946)
    q = spec.position_min + 4.353194101968967e-10 * width
    rng.uniform(0.5, 1.0, spec.n)  # the velocities' draw of test_safety's property: zero speed here
    a = rng.uniform(-1, 1, spec.n) * spec.acceleration_max
    target = spec.position_min + 4.895082474174983e-10 * width
    command = np.clip(target + spec.velocity_max * spec.control_period, spec.position_min, spec.position_max)
    state = ServoState(q=q, v=np.zeros(spec.n), a=a, command=command)
    timing = JointTiming(spec)
    with pytest.raises(TrajectoryError, match="carries .* past the position limits"):
        timing.plan(state, target)
    with pytest.raises(TrajectoryError, match="carries .* past the position limits"):
        timing.run_checked(state, target[None])
    inp = timing._input  # the first attempt alone: toward the target at its stream velocity, synchronized
    inp.current_position, inp.current_velocity, inp.current_acceleration = q.tolist(), [0.0] * spec.n, a.tolist()
    inp.target_position, inp.target_velocity = target.tolist(), timing.stream_velocity(command, target).tolist()
    inp.synchronization = _SYNCHRONIZED
    with pytest.raises(TrajectoryError, match="Ruckig failed"):
        timing._calculate(Trajectory(spec.n), target.tolist())


def _outcome(fn):
    """The servo state (its bytes) that fn() returns, or the TrajectoryError it raises."""
    try:
        state = fn()
    except TrajectoryError as error:
        return str(error)
    return state.vector().tobytes()


def near_limit_stream(spec, rng, k):
    """A moving state near the limits (any acceleration) and k targets pushed into them (also
    `benchmarks/rollout_equality.py`'s hard stream)."""
    width = spec.position_max - spec.position_min
    side = rng.choice([-1.0, 1.0], spec.n)
    limit = np.where(side > 0, spec.position_max, spec.position_min)
    q = limit - side * rng.uniform(0.0, 0.06, spec.n) * width
    v = side * rng.uniform(-0.3, 0.6, spec.n) * spec.velocity_max
    a = rng.uniform(-1.0, 1.0, spec.n) * spec.acceleration_max * (rng.random() < 0.5)
    command = np.clip(q + v * spec.control_period, spec.position_min, spec.position_max)
    steps = side * rng.uniform(-0.6, 0.8, (k, spec.n)) * spec.velocity_max * spec.control_period
    targets = np.clip(command + np.cumsum(steps, axis=0), spec.position_min, spec.position_max)
    return ServoState(q=q, v=v, a=a, command=command), targets


class _CountingTiming(JointTiming):
    """Counts the cycles that run_checked plans again after checking its first attempts."""

    replanned = 0

    def _solve(self, *args, first_attempt=0, **kwargs):
        type(self).replanned += first_attempt == 1
        return super()._solve(*args, first_attempt=first_attempt, **kwargs)


@pytest.mark.parametrize("seed", range(3))
def test_the_range_bound_changes_no_plan(robot, seed):
    """The bound only skips exact checks: with the exact range of every degree of freedom, and
    cycle by cycle with `plan`, every stream ends in the same state, bit for bit, or raises the
    same error; and single plans are the same trajectories."""
    spec = robot.spec
    fast, exact = _CountingTiming(spec), JointTiming(spec, exact_everywhere=True)
    rng = np.random.default_rng(seed)
    _CountingTiming.replanned = 0
    for _ in range(60):
        state, targets = near_limit_stream(spec, rng, int(rng.integers(1, 9)))

        def cycle_by_cycle():
            current = state
            for target in targets:
                current = exact.plan(current, target).end_state()
            return current

        outcome = _outcome(lambda: fast.run_checked(state, targets))
        assert outcome == _outcome(lambda: exact.run_checked(state, targets))
        assert outcome == _outcome(cycle_by_cycle)
        try:
            plans = [timing.plan(state, targets[0]).trajectory for timing in (fast, exact)]
        except TrajectoryError:
            continue
        times = np.linspace(0.0, plans[0].duration, 25)
        samples = [np.array([plan.at_time(t) for t in times]).tobytes() for plan in plans]
        assert plans[0].duration == plans[1].duration and samples[0] == samples[1]
    assert _CountingTiming.replanned > 0  # some first attempts left the limits mid-stream


@pytest.mark.parametrize("seed", range(3))
def test_the_rollout_layout_bounds_what_the_per_trajectory_one_does(robot, seed):
    """The bound that run_checked computes from its column layout (`_Samples`) is the one of
    `piece_range_bound` from each trajectory's own samples (its start, the cycle's end, halfway
    from there to its end, its end), and contains every dense sample."""
    spec = robot.spec
    timing = JointTiming(spec)
    rng = np.random.default_rng(seed)
    while True:  # a stream that the servo can follow
        state, targets = near_limit_stream(spec, rng, 4)
        if isinstance(_outcome(lambda: timing.run_checked(state, targets)), bytes):
            break
    cycle_end = timing._cycle_end
    samples, trajectories, per_trajectory = _Samples(spec.n, cycle_end), [], []
    start, command = [state.q.tolist(), state.v.tolist(), state.a.tolist()], state.command
    for target in targets:
        trajectory = timing.plan(ServoState(*(np.array(x) for x in start), command=command), target).trajectory
        command = target
        samples.add(start, trajectory, trajectory.at_time(cycle_end)[0])
        duration = trajectory.duration
        times = [cycle_end, (cycle_end + duration) / 2, duration]
        if 2 * cycle_end >= duration:  # halves
            times = [duration / 2, duration / 2, duration]
        positions = [start[0]] + [trajectory.at_time(t)[0] for t in times]
        longest = max(np.diff([0.0, *times]))
        assert longest <= duration / 2 + 1e-15  # never looser than two equal pieces
        accel = acceleration_bound(np.array(start[2])[None], spec.acceleration_max)
        low, high = piece_range_bound(np.array(positions), np.full(spec.n, longest**2 / 8), accel[0])
        per_trajectory.append((low, high))
        trajectories.append(trajectory)
        start = [list(x) for x in trajectory.at_time(cycle_end)]
    positions, a0, spread = samples.arrays()
    low, high = piece_range_bound(positions, spread, acceleration_bound(a0, np.tile(spec.acceleration_max, len(targets))))
    low, high = low.reshape(len(targets), spec.n), high.reshape(len(targets), spec.n)
    for i, (trajectory, (low_i, high_i)) in enumerate(zip(trajectories, per_trajectory)):
        np.testing.assert_allclose(high[i], high_i, rtol=0, atol=1e-12)
        np.testing.assert_allclose(low[i], low_i, rtol=0, atol=1e-12)
        dense = np.array([trajectory.at_time(t)[0] for t in np.linspace(0.0, trajectory.duration, 400)])
        assert np.all(dense <= high[i] + 1e-12) and np.all(dense >= low[i] - 1e-12)


class _FirstAttemptFails:
    """Ruckig that raises its own error for the synchronized attempt toward a moving target
    (the stream velocity, the first attempt of a cycle) at cycle `failing`, and plans every
    other call as Ruckig does."""

    def __init__(self, otg, failing: int):
        self.otg, self.failing, self.moving_calls = otg, failing, 0

    def calculate(self, inp, trajectory):
        if any(v != 0.0 for v in inp.target_velocity):
            self.moving_calls += 1
            if self.moving_calls == self.failing + 1:
                raise RuckigError("[ruckig] error in step 1, dof: 6 input:")
        return self.otg.calculate(inp, trajectory)


def test_a_ruckig_failure_of_the_first_attempt_falls_back_to_the_cautious_ones(panda):
    """Ruckig's numerical failures (e.g. "error in step 1" for a degree of freedom already at its
    target) end no plan while a more cautious attempt (to the target at rest) has a profile:
    `plan` takes it, and `run_checked` replans exactly that cycle, so the rollout still equals
    cycle-by-cycle planning."""
    spec = panda.spec
    state = ServoState.at_rest(spec.home)
    step = np.where(np.arange(spec.n) < spec.n - 1, 2e-3, 0.0)  # the arm moves, the gripper rests at its limit
    targets = spec.home + np.outer(np.arange(1, 6), step)
    moving = JointTiming(spec).plan(state, targets[0])  # the first attempt: the target reached moving
    assert np.abs(moving.trajectory.at_time(moving.trajectory.duration)[1]).max() > 1e-3
    failing = JointTiming(spec)
    failing._otg = _FirstAttemptFails(failing._otg, failing=0)
    plan = failing.plan(state, targets[0])
    q_end, v_end, _ = plan.trajectory.at_time(plan.trajectory.duration)
    np.testing.assert_allclose(q_end, targets[0], atol=1e-12)
    np.testing.assert_allclose(v_end, 0.0, atol=1e-12)  # reached at rest: the second attempt

    for cycle in range(len(targets)):
        rolled = JointTiming(spec)
        rolled._otg = _FirstAttemptFails(rolled._otg, failing=cycle)
        stepped = JointTiming(spec)
        stepped._otg = _FirstAttemptFails(stepped._otg, failing=cycle)
        expected = state
        for target in targets:
            expected = stepped.step(expected, target)
        end = rolled.run_checked(state, targets)
        for field in ("q", "v", "a", "command"):
            np.testing.assert_array_equal(getattr(end, field), getattr(expected, field))


def test_a_state_ruckig_finds_no_position_profile_for_brakes_to_rest(panda):
    """The state of a recorded correction episode: joint 7 is 7e-8 rad from its target while
    accelerating at 2.9 rad/s^2, and Ruckig reports "error in step 1" for every position attempt.
    The cycle brakes to rest instead of ending the episode, inside the limits, and the rollout
    plans it as cycle-by-cycle planning does."""
    spec = panda.spec
    q = np.array([0.07523860503924727, 0.2899215951308023, 0.01108648107444533, -2.330228487979897,
                  -0.006361285172374487, 2.620120612157424, 0.8767760094600934, -1.997004693370412e-17])
    v = np.array([-0.002784990829654762, -0.05126762063531322, 0.002796550266947271, -0.001538709537485838,
                  0.0004700652384853732, -0.05029521678604634, -0.0005318131079459892, -4.33680868994201e-19])
    a = np.array([2.160010927118791, 1.080005463559403, -1.440007284745882, 1.800009105932319,
                  -2.160010927118832, 2.880014569491813, 2.880014569491764, 0.0])
    target = np.array([0.07523786758231724, 0.2899068598416582, 0.01108724667127241, -2.3302288813633307,
                       -0.006361209513487284, 2.6201062066891603, 0.876775935924592, 0.0])  # fmt: skip
    state = ServoState(q=q, v=v, a=a, command=target)
    timing = JointTiming(spec)
    inp = timing._input  # every position attempt alone fails in Ruckig
    inp.current_position, inp.current_velocity, inp.current_acceleration = q.tolist(), v.tolist(), a.tolist()
    inp.target_position, inp.target_velocity, inp.synchronization = target.tolist(), [0.0] * spec.n, _UNSYNCHRONIZED
    with pytest.raises(TrajectoryError, match="error in step 1"):
        timing._calculate(Trajectory(spec.n), target.tolist())
    plan = timing.plan(state, target)
    q_end, v_end, a_end = plan.trajectory.at_time(plan.period)
    np.testing.assert_allclose(v_end, 0.0, atol=1e-9)
    np.testing.assert_allclose(a_end, 0.0, atol=1e-9)
    assert np.all(np.array(q_end) >= spec.position_min - POSITION_SLACK)  # the gripper rests at 0 up to round-off
    assert np.all(np.array(q_end) <= spec.position_max + POSITION_SLACK)
    stepped = JointTiming(spec).step(state, target)
    rolled = JointTiming(spec).run_checked(state, target[None])
    for field in ("q", "v", "a", "command"):
        np.testing.assert_array_equal(getattr(rolled, field), getattr(stepped, field))
    follow = JointTiming(spec).plan(stepped, target)  # the next cycle plans toward the target again
    np.testing.assert_allclose(follow.trajectory.at_time(follow.trajectory.duration)[0], target, atol=1e-12)


def test_a_gripper_decelerating_onto_its_limit_turns_back_instead_of_ending_the_episode(aloha):
    """The servo state of a recorded ALOHA correction episode: the left gripper 22 um below its
    open limit, opening at 4.5 mm/s while decelerating at 0.39 m/s^2, commanded to the limit.
    Every profile that ends at rest on the limit passes it by 1-2 um (beyond POSITION_SLACK),
    though braking as hard as the jerk allows turns it 1.9 um short of it: the gripper turns
    back there, the other joints keep their profiles toward the target, and the next cycle
    reaches the limit from where it turned."""
    spec = aloha.spec
    q = np.array([0.020610123982827414, -0.9801969113652124, 1.058900964300373, -0.021250500861034624,
                  0.13142295273755758, 0.015704338253628346, 0.03697842818356122, 0.03270142321821548,
                  -0.8951178652900869, 1.171786202879784, -0.011058838724588124, -0.42516143900405934,
                  0.010195359087117096, 0.0369338155577934])  # fmt: skip
    v = np.array([0.10468689738221708, 0.19661189518057104, -0.34664126527788397, -0.1486013107419744,
                  0.4165709314049866, 0.09972233301453634, 0.0045391174941404695, 0.04195602747271654,
                  -0.09332427891839339, 0.04530924127976729, -0.026655388059578948, -0.11787620428453957,
                  0.03684655728732347, 0.0019874958049237506])  # fmt: skip
    a = np.zeros(14)
    a[6] = -0.3883165678506476
    target = np.array([0.02748965527721651, -0.9662393796511639, 1.0426381135240796, -0.03029780191505,
                       0.16047175504079011, 0.023433025696603393, 0.037, 0.038891172780583495,
                       -0.8968175899985904, 1.1766474973044467, -0.009130659236718344, -0.4347299708750077,
                       0.008274042057567052, 0.036336968707573844])  # fmt: skip
    assert target[6] == spec.position_max[6]
    timing = JointTiming(spec)
    state = ServoState(q=q, v=v, a=a, command=target)
    inp = timing._input  # reaching the limit at rest, each joint on its own, passes it by about 1 um
    inp.current_position, inp.current_velocity, inp.current_acceleration = q.tolist(), v.tolist(), a.tolist()
    inp.target_position, inp.target_velocity, inp.synchronization = target.tolist(), [0.0] * spec.n, _UNSYNCHRONIZED
    at_rest = Trajectory(spec.n)
    timing._calculate(at_rest, target.tolist())
    assert at_rest.position_extrema[6].max > spec.position_max[6] + 5 * POSITION_SLACK
    plan = timing.plan(state, target)
    extrema = plan.trajectory.position_extrema
    assert max(e.max - high for e, high in zip(extrema, spec.position_max)) <= POSITION_SLACK
    assert max(low - e.min for e, low in zip(extrema, spec.position_min)) <= POSITION_SLACK
    assert spec.position_max[6] - extrema[6].max > 1e-6  # it turned short of the limit
    others = [d for d in range(spec.n) if d != 6]
    for t in (0.005, plan.period):  # the other joints keep their profiles toward the target at rest
        np.testing.assert_array_equal(np.array(plan.trajectory.at_time(t)[0])[others], np.array(at_rest.at_time(t)[0])[others])
    stepped = JointTiming(spec).step(state, target)
    rolled = JointTiming(spec).run_checked(state, target[None])
    for field in ("q", "v", "a", "command"):
        np.testing.assert_array_equal(getattr(rolled, field), getattr(stepped, field))
    follow = JointTiming(spec).plan(stepped, target)
    assert follow.trajectory.position_extrema[6].max <= spec.position_max[6] + POSITION_SLACK
    assert abs(follow.trajectory.at_time(follow.trajectory.duration)[0][6] - target[6]) < 1e-12


def _rest_stop(spec, dof: int, v: float, a: float) -> float:
    """How far degree of freedom `dof` travels from velocity v and acceleration a to rest (v = a
    = 0) on the time-optimal stop (Ruckig's velocity control)."""
    from ruckig import ControlInterface, InputParameter, Ruckig

    inp = InputParameter(1)
    inp.control_interface = ControlInterface.Velocity
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [v], [a]
    inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration = [spec.velocity_max[dof]], [spec.acceleration_max[dof]]
    inp.max_jerk = [spec.jerk_max[dof]]
    stop = Trajectory(1)
    Ruckig(1).calculate(inp, stop)
    return stop.position_extrema[0].max


@settings(max_examples=200, deadline=None)
@given(speed=st.floats(0.01, 1.0), accel=st.floats(-1.0, 1.0), share=st.floats(0.0, 1.0), seed=st.integers(0, 2**32 - 1))
def test_a_target_on_a_limit_approached_from_a_state_that_can_stop_short_is_planned_inside(aloha, speed, accel, share, seed):
    """A gripper opening at `speed` v_max with acceleration `accel` a_max, commanded onto its
    limit from a gap between how far it must travel before it can turn back
    (`unavoidable_range`) and how far it travels to come to rest (`share` of the way from the
    one to the other), where no profile that ends at rest on the limit stays inside; the arm
    joints move toward random targets. Some trajectory stays inside, so the cycle is planned,
    inside the limits."""
    from controllers.extrema import unavoidable_range

    spec = aloha.spec
    g = 6
    v_g, a_g = speed * spec.velocity_max[g], accel * spec.acceleration_max[g]
    turn = unavoidable_range(np.zeros(1), np.array([v_g]), np.array([a_g]), spec.acceleration_max[[g]],
                             spec.jerk_max[[g]])[1][0]  # fmt: skip
    rest = _rest_stop(spec, g, v_g, a_g)
    if rest - turn < 10 * POSITION_SLACK:
        return  # no state between the two to test
    rng = np.random.default_rng(seed)
    q = aloha.random_configuration(rng, margin=0.2)
    q[g] = spec.position_max[g] - (turn + share * (rest - turn))
    v = rng.uniform(-0.3, 0.3, spec.n) * spec.velocity_max
    v[g] = v_g
    a = np.zeros(spec.n)
    a[g] = a_g
    target = np.clip(q + rng.uniform(-1, 1, spec.n) * spec.velocity_max * spec.control_period, spec.position_min,
                     spec.position_max)  # fmt: skip
    target[g] = spec.position_max[g]
    plan = JointTiming(spec).plan(ServoState(q=q, v=v, a=a, command=target), target)
    extrema = plan.trajectory.position_extrema
    assert max(e.max - hi for e, hi in zip(extrema, spec.position_max)) <= POSITION_SLACK
    assert max(lo - e.min for e, lo in zip(extrema, spec.position_min)) <= POSITION_SLACK
