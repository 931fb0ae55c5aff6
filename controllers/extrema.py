"""Position range of a Ruckig trajectory: a cheap conservative bound, and the exact range; and
the range that every trajectory from a state covers, whatever its target (`unavoidable_range`).

Ruckig's free edition's own `Trajectory.position_extrema` misses extrema of some profiles
(pantor/ruckig#215, fixed only in the Pro edition): it reported 1.7569 rad for a Panda trajectory
that reaches 1.8815 rad, past the 1.7628 rad limit (its `Profile::get_position_extrema` looks for
zeros of the velocity only in phases with jerk, not in those of constant acceleration). Do not
trust it. Nor does `Trajectory.get_first_time_at_position` tell exactly whether a level is
reached: its cubic root finder (`roots::solve_cubic`, with absolute DBL_EPSILON thresholds on
quantities that are themselves that small for phases of milliseconds) misses real crossings (a
level 9.1e-3 rad below an ALOHA joint's start, which its trajectory passes by 1.0e-3 rad, was
reported as never reached) and reports crossings that do not happen (near the end of a profile
that comes to rest on its target). The exact range here comes from the trajectory's
piecewise-constant-jerk profiles themselves: within each phase, p(t) = p0 + v0 t + a0 t^2 / 2 +
j t^3 / 6, whose extrema are at the phase's ends or where v(t) = v0 + a0 t + j t^2 / 2 = 0.

Copying the profiles out of Ruckig costs more than that arithmetic, so a caller first bounds the
range with `position_range_bound` (`piece_range_bound` in the layout of the rollout's hot path),
from a few positions of the trajectory that `Trajectory.at_time` gives for all degrees of freedom
at once, and computes the exact range only for the degrees of freedom whose bound reaches a limit.

Why the bound holds. Every phase of a Ruckig position trajectory keeps |a| <= max(a_max, |a0|),
a0 its initial acceleration: the braking pre-phase ramps an initial acceleration beyond a_max down
to it and then holds it, or brakes the velocity at -a_max (Ruckig's `BrakeProfile`); the
seven-phase profile is accepted only with its acceleration plateaus a[1], a[3], a[5] within
a_max + 1e-12 and its final acceleration within 1e-10 of the target's (zero here), and its
acceleration is linear in between (`Profile::check`); after its own profile a degree of freedom
keeps its final acceleration. `acceleration_bound` A adds `A_SLACK` for those tolerances. So on
any piece of the trajectory of duration h, between the positions p0 and ph that `at_time` gives at
its ends, g(t) = p(t) - p0 - (ph - p0) t / h vanishes at both ends and g'' = a >= -A; then
phi(t) = g(t) - A t (h - t) / 2 has phi'' = a + A >= 0 (phi' is continuous, v being so, and
nondecreasing), so phi is convex, phi <= max(phi(0), phi(h)) = 0, and

    p(t) <= p0 + (ph - p0) t / h + A t (h - t) / 2 <= max(p0, ph) + A h^2 / 8;

the mirror image, -p, gives p(t) >= min(p0, ph) - A h^2 / 8. Splitting a trajectory of duration D
into S pieces between positions sampled with `at_time` divides the excursion A D^2 / 8 by S^2.
The bound uses neither the velocities nor v_max (Ruckig's profile may exceed v_max at the start
when both v0 and a0 are high). Its round-off (about 1e-15 rad) lies far inside the slack that the
exact check allows beyond a limit, so a degree of freedom the bound keeps inside a limit also
passes the exact check.
"""

from __future__ import annotations

import itertools
import math
from typing import Iterable, Sequence

import numpy as np
from ruckig import Trajectory

_EPS = 1e-12
#: Relative slack on the acceleration bound: Ruckig's tolerances (1e-10 absolute at most).
A_SLACK = 1e-6


def acceleration_bound(a0: np.ndarray, a_max: np.ndarray) -> np.ndarray:
    """Bound (..., n) on |a| over a whole Ruckig trajectory that starts at acceleration a0
    (..., n), with acceleration limits a_max (n,): max(a_max, |a0|) (1 + A_SLACK)."""
    return np.maximum(a_max, np.abs(a0)) * (1.0 + A_SLACK)


def unavoidable_range(
    q: np.ndarray, v: np.ndarray, a: np.ndarray, a_max: np.ndarray, j_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The positions that every trajectory from the state (q, v, a) reaches, whatever its target:
    its motion carries it at least down to `low` and up to `high` before it can turn back.

    Toward lower positions, the velocity at every instant is highest when the acceleration rises
    as fast as the jerk limit allows to the bound A of `acceleration_bound`: a*(t) = min(a0 + j t,
    A). Every trajectory within those limits has a(t) <= a*(t), hence v(t) <= v*(t) and p(t) <=
    p*(t) at every t; so at the instant t_b where v* returns to zero (p* at its lowest), every
    trajectory is at or below low = p*(t_b). No such instant (v* never negative): low = q. The
    upper end is the mirror image. A state at a limit, at rest, with its acceleration pointing out
    of the limits passes the limit by 2 |a0|^3 / (3 j^2) at the least.

    Args:
        q, v, a: (n,) positions (rad or m), velocities, accelerations.
        a_max, j_max: (n,) acceleration and jerk limits.

    Returns:
        low, high: (n,) each, low <= q <= high.
    """
    # toward lower positions (x = q) and toward higher ones (x = -q) at once, on a leading axis
    x, vx, ax = (np.stack([s, -s]) for s in (q, v, a))
    cap = acceleration_bound(a, a_max)
    rise = (cap - ax) / j_max  # until a* reaches A
    v_rise = vx + rise * (ax + rise * (j_max * 0.5))
    x_rise = x + rise * (vx + rise * (ax * 0.5 + rise * (j_max / 6.0)))
    t_slowest = np.maximum(-ax / j_max, 0.0)  # where a* = 0: v* at its lowest, within the rise
    v_slowest = vx + t_slowest * (ax + t_slowest * (j_max * 0.5))
    # v* back at zero: within the rise (the later root of v0 + a0 t + j t^2 / 2), or after it
    t_within = (np.sqrt(np.maximum(ax * ax - 2.0 * j_max * vx, 0.0)) - ax) / j_max
    x_within = x + t_within * (vx + t_within * (ax * 0.5 + t_within * (j_max / 6.0)))
    t_after = -v_rise / cap
    x_after = x_rise + t_after * (v_rise + t_after * (cap * 0.5))
    lowest = np.where(v_slowest >= 0.0, x, np.where(v_rise >= 0.0, x_within, x_after))
    return np.minimum(lowest[0], q), np.maximum(-lowest[1], q)


def position_range_bound(
    samples: np.ndarray, step: np.ndarray, accel: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Conservative lowest and highest position of each degree of freedom over a stretch of a
    Ruckig trajectory sampled at S + 1 equally spaced times, during which |a| <= accel (see the
    module docstring for the proof: the bound of each of the S pieces between two samples).

    Args:
        samples: (..., S + 1, n) positions at times 0, h, ..., S h.
        step: (...,) h (s).
        accel: (..., n) bound on |a| (`acceleration_bound`).

    Returns:
        low, high: (..., n).
    """
    *batch, times, n = samples.shape
    positions = np.moveaxis(samples, -2, 0).reshape(times, -1)
    spread = np.repeat(np.reshape(step, -1) ** 2 * 0.125, n)
    low, high = piece_range_bound(positions, spread, np.broadcast_to(accel, (*batch, n)).reshape(-1))
    return low.reshape(*batch, n), high.reshape(*batch, n)


def piece_range_bound(
    positions: np.ndarray, spread: np.ndarray, accel: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The bound of `position_range_bound` in the layout that the hot path builds without copies:
    m independent stretches (a degree of freedom of a trajectory each), one per column, so that
    every operation runs over whole contiguous rows.

    Args:
        positions: (S + 1, m) positions at S + 1 increasing times from each stretch's start to
            its end, no two consecutive ones more than h apart (the pieces may differ in length).
        spread: (m,) h^2 / 8 of each stretch (s^2).
        accel: (m,) bound on |a| over each stretch (`acceleration_bound`).

    Returns:
        low, high: (m,), the lowest and highest sample beyond which no piece reaches.
    """
    excursion = accel * spread
    return np.minimum.reduce(positions, axis=0) - excursion, np.maximum.reduce(positions, axis=0) + excursion


def position_ranges(selection: Iterable[tuple[Trajectory, Iterable[int]]]) -> tuple[list[float], list[float]]:
    """Exact lowest and highest position of the selected degrees of freedom of the selected
    trajectories, pairs (trajectory, its dofs), over their whole jerk profiles (the braking
    pre-phase included): two lists, one entry per degree of freedom in the order given.

    The candidates of each phase are its ends and the zeros of its velocity strictly inside it
    (the two roots (-a0 +- root) / jerk, or -v0 / a0 without jerk), each evaluated as
    p0 + t (v0 + t (a0 / 2 + t jerk / 6)). Plain Python, one phase after another: a few degrees of
    freedom at a time are what the range check asks for, and that costs less than the fixed cost
    of an array computation. A degree of freedom whose motion holds a NaN (at the start or end of
    a phase that lasts, or where a zero-length one stands) gets the range (NaN, NaN), which no
    limit check passes; an infinity makes its range infinite.
    """
    lows: list[float] = []
    highs: list[float] = []
    for trajectory, dofs in selection:
        section = trajectory.profiles[0]
        for dof in dofs:
            profile = section[dof]
            p = profile.p
            low, high, check = _widen(p[0], p[0], 0.0, zip(p, profile.v, profile.a, profile.j, profile.t))
            brake = profile.brake
            if brake.duration > 0.0:  # its second phase holds a state only when it lasts
                phases = zip(brake.p, brake.v, brake.a, brake.j, brake.t)
                if brake.t[1] <= 0.0:
                    phases = itertools.islice(phases, 1)
                low, high, check = _widen(low, high, check, phases)
            if math.isnan(check):
                low = high = math.nan
            lows.append(low)
            highs.append(high)
    return lows, highs


def _widen(
    low: float, high: float, check: float, phases: Iterable[tuple[float, float, float, float, float]]
) -> tuple[float, float, float]:
    """The range [low, high] widened by `phases` (p0, v0, a0, jerk, duration), durations >= 0 as
    Ruckig's, and `check` plus the end position of every phase that lasts and the start of every
    one that does not (NaN if one of them is)."""
    for p0, v0, a0, jerk, duration in phases:
        if p0 < low:
            low = p0
        elif p0 > high:
            high = p0
        if duration == 0.0:  # its start point only
            check += p0
            continue
        half = a0 / 2.0
        x = p0 + duration * (v0 + duration * (half + duration * jerk / 6.0))
        check += x
        if x < low:
            low = x
        elif x > high:
            high = x
        # the zeros of the velocity strictly inside: two roots with jerk, -v0 / a0 without
        if jerk > _EPS or jerk < -_EPS:
            discriminant = a0 * a0 - 2.0 * jerk * v0
            if discriminant < 0.0:
                continue
            root = math.sqrt(discriminant)
            zero = (-a0 + root) / jerk
            if 0.0 < zero < duration:
                x = p0 + zero * (v0 + zero * (half + zero * jerk / 6.0))
                if x < low:
                    low = x
                elif x > high:
                    high = x
            zero = (-a0 - root) / jerk
        elif a0 > _EPS or a0 < -_EPS:
            zero = v0 / -a0
        else:
            continue
        if 0.0 < zero < duration:
            x = p0 + zero * (v0 + zero * (half + zero * jerk / 6.0))
            if x < low:
                low = x
            elif x > high:
                high = x
    return low, high, check


def trajectory_position_range(
    trajectory: Trajectory, dofs: Sequence[int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Exact lowest and highest position of each degree of freedom in `dofs` (default all) over a
    whole Ruckig trajectory, shapes (len(dofs),) each, from its jerk profiles (the braking
    pre-phase included; phases of zero duration contribute their start point only)."""
    dofs = range(trajectory.degrees_of_freedom) if dofs is None else dofs
    low, high = position_ranges([(trajectory, dofs)])
    return np.array(low, dtype=np.float64), np.array(high, dtype=np.float64)
