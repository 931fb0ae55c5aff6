"""Continuation costs of a handoff in joint space (eq:preference_cost), and pairwise preference.

The handoff pair is (u_{r+k-1}, a_0): the last outgoing command and the first command the new
chunk executes. With the channel scales W = diag(w) of the RobotSpec and ||x||_W^2 = x^T W x,

    J_jump  = ||a_0 - u_{r+k-1}||_W^2
    J_trend = ||(a_0 - u_{r+k-1}) - (u_{r+k-1} - u_{r+k-2})||_W^2
    J_cont  = lambda_0 J_jump + lambda_1 J_trend

Units: rad^2 (joint channels with scale 1). Everything is vectorized over leading batch axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bicpo_wbc.errors import BicpoError


class CostError(BicpoError, ValueError):
    """Bad input to the continuation costs: shapes, non-finite values, k < 2."""


@dataclass(frozen=True)
class ContinuationCosts:
    """J_jump, J_trend and J_cont, each of the candidates' batch shape (...,)."""

    jump: np.ndarray
    trend: np.ndarray
    total: np.ndarray


@dataclass(frozen=True)
class Preference:
    """The outcome of comparing candidate 0 with candidate 1.

    Attributes:
        preferred: index (0 or 1) of the lower-cost candidate.
        rejected: index of the other.
        margin: J_cont(rejected) - J_cont(preferred) > the threshold.
    """

    preferred: int
    rejected: int
    margin: float


def _finite(name: str, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise CostError(f"{name} contains non-finite values")
    return x


def continuation_costs(
    first_commands: np.ndarray,
    outgoing: np.ndarray,
    scales: np.ndarray,
    lambda_jump: float = 1.0,
    lambda_trend: float = 1.0,
) -> ContinuationCosts:
    """Costs of candidates taking over from an outgoing command sequence (eq:preference_cost).

    Args:
        first_commands: (..., n) a_0 of each candidate (de-normalized joint commands).
        outgoing: (k, n) the executed outgoing commands u_r..u_{r+k-1}, k >= 2; only the last two
            enter. Or (..., k, n) with the candidates' batch shape, one sequence per candidate.
        scales: (n,) the diagonal of W, >= 0.
        lambda_jump, lambda_trend: lambda_0 and lambda_1, >= 0.

    Raises:
        CostError: k < 2 (no trend is defined), shape mismatch, non-finite or negative values.
    """
    a0 = _finite("first_commands", first_commands)
    outgoing = _finite("outgoing", outgoing)
    w = _finite("scales", scales)
    if w.ndim != 1 or np.any(w < 0):
        raise CostError(f"scales must be a non-negative vector (n,), got shape {w.shape}")
    n = w.shape[0]
    if a0.shape[-1:] != (n,):
        raise CostError(f"first_commands have shape {a0.shape}, expected (..., {n})")
    if outgoing.ndim < 2 or outgoing.shape[-1] != n:
        raise CostError(f"outgoing commands have shape {outgoing.shape}, expected (k, {n}) or (..., k, {n})")
    if outgoing.shape[-2] < 2:
        raise CostError(f"k = {outgoing.shape[-2]}: the trend needs the last two outgoing commands (k >= 2)")
    if outgoing.ndim > 2 and outgoing.shape[:-2] != a0.shape[:-1]:
        raise CostError(f"outgoing batch shape {outgoing.shape[:-2]} differs from the candidates' {a0.shape[:-1]}")
    if lambda_jump < 0 or lambda_trend < 0 or not np.isfinite(lambda_jump + lambda_trend):
        raise CostError(f"lambda_jump {lambda_jump} and lambda_trend {lambda_trend} must be finite and >= 0")
    last, before_last = outgoing[..., -1, :], outgoing[..., -2, :]
    step = a0 - last
    jump = np.sum(w * step**2, axis=-1)
    trend = np.sum(w * (step - (last - before_last)) ** 2, axis=-1)
    return ContinuationCosts(jump=jump, trend=trend, total=lambda_jump * jump + lambda_trend * trend)


def step_costs(commands: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """||u_t - u_{t-1}||_W^2 of an executed command stream, for t = 1..T-1.

    Args:
        commands: (T, n) the executed commands, one per control cycle, T >= 0.
        scales: (n,) the diagonal of W, >= 0.

    Returns:
        (max(T-1, 0),) step costs, rad^2.

    Raises:
        CostError: wrong shapes, non-finite or negative values.
    """
    u = _finite("commands", commands)
    w = _finite("scales", scales)
    if w.ndim != 1 or np.any(w < 0):
        raise CostError(f"scales must be a non-negative vector (n,), got shape {w.shape}")
    if u.ndim != 2 or u.shape[1] != w.shape[0]:
        raise CostError(f"commands have shape {u.shape}, expected (T, {w.shape[0]})")
    if u.shape[0] < 2:
        return np.zeros(0)
    return np.sum(w * np.diff(u, axis=0) ** 2, axis=-1)


def seam_ratios(commands: np.ndarray, handoff_cycles, scales: np.ndarray) -> np.ndarray:
    """Each handoff's J_jump over the mean same-W step cost of the policy's own interior steps
    (DESIGN.md, "Measuring a claim"): 1.0 means the seam is as smooth as the chunk.

    A handoff at cycle c executes a_0 = u_c after u_{c-1}, so its J_jump is ||u_c - u_{c-1}||_W^2.
    The interior steps are the steps u_{t-1} -> u_t of the same stream after the first handoff
    (before it the robot holds its setpoint) that are no handoff: t > c_first, t not in
    `handoff_cycles`.

    Args:
        commands: (T, n) the episode's executed commands, one per control cycle.
        handoff_cycles: (H,) the cycles at which a new chunk took over, strictly increasing,
            each in 1..T-1.
        scales: (n,) the diagonal of W, >= 0.

    Returns:
        (H,) seam ratios: nan for every handoff of a stream without interior steps; where the
        interior steps all cost 0, inf for a handoff with J_jump > 0 and 1.0 for one without.

    Raises:
        CostError: bad shapes or values, handoff cycles out of range or not increasing.
    """
    steps = step_costs(commands, scales)
    cycles = np.asarray(handoff_cycles)
    if cycles.ndim != 1 or (cycles.size and not np.issubdtype(cycles.dtype, np.integer)):
        raise CostError(f"handoff_cycles must be a vector of ints (H,), got {cycles.dtype} of shape {cycles.shape}")
    if cycles.size == 0:
        return np.zeros(0)
    if cycles[0] < 1 or cycles[-1] > steps.size or np.any(np.diff(cycles) <= 0):
        raise CostError(
            f"handoff cycles must increase strictly within 1..{steps.size} (T = {steps.size + 1} commands)"
        )
    jumps = steps[cycles - 1]  # step t = c is steps[c - 1]
    interior = np.ones(steps.size, dtype=bool)
    interior[: cycles[0]] = False  # steps t <= c_first
    interior[cycles - 1] = False
    if not interior.any():
        return np.full(cycles.size, np.nan)
    scale = float(steps[interior].mean())
    if scale == 0.0:
        return np.where(jumps > 0, np.inf, 1.0)
    return jumps / scale


def prefer(cost_0: float, cost_1: float, threshold: float) -> Preference | None:
    """The preferred of two candidates by J_cont, or None ("no preference") when the costs differ
    by no more than `threshold` (>= 0)."""
    cost_0, cost_1 = float(cost_0), float(cost_1)
    if not (np.isfinite(cost_0) and np.isfinite(cost_1)):
        raise CostError(f"costs must be finite, got {cost_0}, {cost_1}")
    if not (np.isfinite(threshold) and threshold >= 0):
        raise CostError(f"margin threshold {threshold} must be finite and >= 0")
    margin = abs(cost_1 - cost_0)
    if margin <= threshold:
        return None
    preferred = 0 if cost_0 < cost_1 else 1
    return Preference(preferred=preferred, rejected=1 - preferred, margin=margin)
