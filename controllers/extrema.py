"""Position range of a Ruckig trajectory: a cheap conservative bound, and the exact range.

Ruckig's free edition's own `Trajectory.position_extrema` misses extrema of some profiles
(pantor/ruckig#215, fixed only in the Pro edition): it reported 1.7569 rad for a Panda trajectory
that reaches 1.8815 rad, past the 1.7628 rad limit. Do not trust it. The exact range here comes
from the trajectory's piecewise-constant-jerk profiles themselves: within each phase,
p(t) = p0 + v0 t + a0 t^2 / 2 + j t^3 / 6, whose extrema are at the phase's ends or where
v(t) = v0 + a0 t + j t^2 / 2 = 0.

Copying the profiles out of Ruckig costs more than the arithmetic, so a caller first asks
`position_range_bound`, which needs only the trajectory's two end states, and computes the exact
range only for the degrees of freedom whose bound reaches a limit.

Why the bound holds. Every phase of a Ruckig position trajectory keeps |a| <= A = max(a_max, |a0|):
the braking pre-phase ramps an initial acceleration beyond a_max down to it and then holds it,
or brakes the velocity at -a_max (Ruckig's `BrakeProfile`); the seven-phase profile is accepted
only with its acceleration plateaus a[1], a[3], a[5] within a_max + 1e-12 and its final
acceleration within 1e-10 of the target's (zero here), and its acceleration is linear in between
(`Profile::check`); after its own profile a degree of freedom keeps its final acceleration.
`A_SLACK` covers those 1e-10. So over the duration D, with the start (p0, v0) and the end (pf, vf)
as Ruckig integrates them, v0 - A t <= v(t) <= v0 + A t and vf - A (D - t) <= v(t) <= vf + A (D - t),
and integrating,

    p(t) <= F(t) = p0 + v0 t + A t^2 / 2,        p(t) <= G(t) = pf - vf (D - t) + A (D - t)^2 / 2.

F - G is linear in t with slope v0 - vf + A D > 0 (the velocity cannot change by more than A D),
so it changes sign once, at t*; below t* the smaller of the two convex functions is F, above it
G, and a convex function peaks at an end of an interval: max p <= max(p0, pf, F(clip(t*, 0, D))).
The lower bound is the mirror image. The bound does not use v_max: Ruckig's profile may exceed
it at the start when both v0 and a0 are high.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
from ruckig import Trajectory

_EPS = 1e-12
#: Relative slack on the acceleration bound A: Ruckig's tolerances (1e-10 absolute at most).
A_SLACK = 1e-6
#: Phases per degree of freedom in `profile_phases`: the two braking pre-phases, then seven.
PHASES = 9


def position_range_bound(
    p0: np.ndarray,
    v0: np.ndarray,
    a0: np.ndarray,
    pf: np.ndarray,
    vf: np.ndarray,
    duration: np.ndarray | float,
    a_max: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Conservative lowest and highest position of each degree of freedom over a Ruckig trajectory
    of `duration` D (s) from (p0, v0, a0) to the end (pf, vf) as the trajectory reports it at D
    (see the module docstring for the proof).

    Args:
        p0, v0, a0, pf, vf: start position, velocity, acceleration and end position, velocity,
            shapes (..., n), broadcasting with duration (..., 1) or a float.
        a_max: (n,) acceleration limits.

    Returns:
        low, high: (..., n). A degree of freedom whose premise |v0 - vf| < A D fails (Ruckig broke
        its own acceleration limit) gets (-inf, inf), so that the caller checks it exactly.
    """
    accel = np.maximum(a_max, np.abs(a0)) * (1.0 + A_SLACK)
    swing = accel * duration
    half = swing * (duration / 2.0)
    gap = pf - p0 - vf * duration
    turn = v0 - vf
    # crossing times of F and G (upper) and of their mirror images (lower), clipped to [0, D]
    up = np.minimum(np.maximum((gap + half) / (turn + swing), 0.0), duration)
    down = np.minimum(np.maximum((gap - half) / (turn - swing), 0.0), duration)
    high = np.maximum(np.maximum(p0, pf), p0 + up * (v0 + up * (accel / 2.0)))
    low = np.minimum(np.minimum(p0, pf), p0 + down * (v0 - down * (accel / 2.0)))
    broken = ~(np.abs(turn) < swing)
    if broken.any():
        high = np.where(broken, np.inf, high)
        low = np.where(broken, -np.inf, low)
    return low, high


def profile_phases(selection: Iterable[tuple[Trajectory, Iterable[int]]]) -> np.ndarray:
    """Every phase of the selected degrees of freedom of the selected trajectories, pairs
    (trajectory, its dofs): array (m, 5, PHASES) of (p0, v0, a0, jerk, duration) per phase, one
    row per degree of freedom in the order given.

    The seven profile phases always count (a zero-length one is its start point); a braking
    pre-phase counts only when it lasts (an unused one holds no state): in its slot stands a copy
    of a phase that counts, which adds no new point to the range.
    """
    rows = []
    for trajectory, dofs in selection:
        section = trajectory.profiles[0]
        for dof in dofs:
            profile = section[dof]
            p, v, a, j, t = profile.p, profile.v, profile.a, profile.j, profile.t
            brake = profile.brake
            if brake.duration > 0.0:
                bp, bv, ba, bj, bt = brake.p, brake.v, brake.a, brake.j, brake.t
                i = 1 if bt[1] > 0.0 else 0
                rows.append([
                    [bp[0], bp[i], *p[:7]], [bv[0], bv[i], *v[:7]], [ba[0], ba[i], *a[:7]],
                    [bj[0], bj[i], *j], [bt[0], bt[i], *t],
                ])  # fmt: skip
            else:
                rows.append([
                    [p[0], p[0], *p[:7]], [v[0], v[0], *v[:7]], [a[0], a[0], *a[:7]],
                    [j[0], j[0], *j], [t[0], t[0], *t],
                ])  # fmt: skip
    return np.array(rows, dtype=np.float64).reshape(len(rows), 5, PHASES)


def phase_position_range(phases: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact lowest and highest position over phases (m, 5, PHASES) from `profile_phases`,
    shapes (m,) each: every phase's ends and the zeros of its velocity inside it."""
    p0, v0, a0, jerk, duration = phases.transpose(1, 0, 2)
    has_jerk = np.abs(jerk) > _EPS
    safe_jerk = np.where(has_jerk, jerk, 1.0)
    discriminant = a0 * a0 - 2.0 * jerk * v0
    root = np.sqrt(np.maximum(discriminant, 0.0))
    linear = ~has_jerk & (np.abs(a0) > _EPS)
    # candidate times (5, m, PHASES): where v = 0 (two roots, or one without jerk), both ends
    t = np.array([
        (-a0 + root) / safe_jerk, (-a0 - root) / safe_jerk, -v0 / np.where(linear, a0, 1.0),
        duration, np.zeros_like(duration),
    ])  # fmt: skip
    valid = (t >= 0.0) & (t <= duration)
    real = has_jerk & (discriminant >= 0.0)
    valid[:3] &= np.array([real, real, linear])
    t = np.where(valid, t, 0.0)
    value = p0 + t * (v0 + t * (a0 / 2.0 + t * jerk / 6.0))
    # an invalid candidate became t = 0, the phase's start, itself a candidate
    return value.min(axis=(0, 2)), value.max(axis=(0, 2))


def trajectory_position_range(
    trajectory: Trajectory, dofs: Sequence[int] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Exact lowest and highest position of each degree of freedom in `dofs` (default all) over a
    whole Ruckig trajectory, shapes (len(dofs),) each, from its jerk profiles (the braking
    pre-phase included; phases of zero duration contribute their start point only)."""
    dofs = range(trajectory.degrees_of_freedom) if dofs is None else dofs
    return phase_position_range(profile_phases([(trajectory, dofs)]))
