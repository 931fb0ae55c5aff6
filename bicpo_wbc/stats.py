"""Statistics of an evaluation: intervals over episodes and paired comparisons of two rows.

Every row of a table runs on the same episodes (`bicpo_wbc.evaluate`: episode i of a set is
seeded (seed, i)), so two rows are compared pair by pair: the bootstrap draws episodes, and the
same draw applies to both rows. A row's mean cost is a mean over its handoffs, pooled over
episodes: sum of the episodes' costs over the sum of their handoff counts. An episode's handoffs
stay together in every resample (a cluster bootstrap), so episodes with many handoffs count as
many handoffs, and the interval still reflects that episodes, not handoffs, are independent.

Intervals are percentile intervals of B resamples (DEFAULT_RESAMPLES) drawn from
`numpy.random.default_rng(seed)`: the same inputs and seed give the same interval. Pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bicpo_wbc.errors import BicpoError

#: Bootstrap resamples of every interval.
DEFAULT_RESAMPLES = 2000


class StatsError(BicpoError, ValueError):
    """Bad input to a statistic: empty or mismatched episode sets, wrong shapes, non-finite or
    negative values, a level outside (0, 1)."""


@dataclass(frozen=True)
class Interval:
    """A point estimate and its percentile bootstrap interval.

    Attributes:
        estimate: the statistic on the episodes as they are (nan where it is undefined).
        low, high: the interval's ends at `level` (nan where fewer than two resamples define it).
        level: the interval's coverage, e.g. 0.95.
        resamples: the resamples on which the statistic was defined (a ratio is undefined on a
            resample whose handoffs all have zero cost, or that holds no handoff).
    """

    estimate: float
    low: float
    high: float
    level: float
    resamples: int

    def as_list(self) -> list[float]:
        """[estimate, low, high], for JSON."""
        return [self.estimate, self.low, self.high]


@dataclass(frozen=True)
class PairedComparison:
    """Row B against row A on the same episodes.

    Attributes:
        episodes: the number of episode pairs.
        success_difference: SR_B - SR_A with its paired bootstrap interval.
        discordant: (A succeeded and B failed, B succeeded and A failed) episode counts.
        mcnemar_p: the exact two-sided McNemar p-value of the discordant counts (`mcnemar_exact`).
        jump_ratio, trend_ratio: mean J_jump (J_trend) of B over A's, pooled over handoffs, with
            the paired cluster bootstrap interval of the log ratio (given as a ratio).
    """

    episodes: int
    success_difference: Interval
    discordant: tuple[int, int]
    mcnemar_p: float
    jump_ratio: Interval
    trend_ratio: Interval


def _check_level(level: float) -> None:
    if not (0.0 < level < 1.0):
        raise StatsError(f"level {level}: expected a coverage in (0, 1)")


def _check_resamples(resamples: int) -> None:
    if resamples < 1:
        raise StatsError(f"resamples = {resamples}: expected at least 1")


def _vector(name: str, values, *, nonnegative: bool = False) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise StatsError(f"{name} has shape {x.shape}: expected a non-empty vector (episodes,)")
    if not np.all(np.isfinite(x)):
        raise StatsError(f"{name} contains non-finite values")
    if nonnegative and np.any(x < 0):
        raise StatsError(f"{name} contains negative values")
    return x


def _outcomes(name: str, values) -> np.ndarray:
    x = np.asarray(values)
    if x.ndim != 1 or x.size == 0:
        raise StatsError(f"{name} has shape {x.shape}: expected a non-empty vector (episodes,)")
    if x.dtype != bool and not np.all((x == 0) | (x == 1)):
        raise StatsError(f"{name}: success outcomes must be booleans (or 0/1)")
    return x.astype(bool)


def _same_episodes(n_a: int, n_b: int, seeds_a, seeds_b) -> None:
    if n_a != n_b:
        raise StatsError(f"paired rows need the same episodes: {n_a} episodes against {n_b}")
    if (seeds_a is None) != (seeds_b is None):
        raise StatsError("paired rows need the same episodes: episode seeds given for one row only")
    if seeds_a is not None and np.asarray(seeds_a).tolist() != np.asarray(seeds_b).tolist():
        raise StatsError("paired rows need the same episodes: their episode seeds differ")


def resample_indices(episodes: int, resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> np.ndarray:
    """(resamples, episodes) episode indices drawn with replacement from
    `numpy.random.default_rng(seed)`; every paired statistic of one comparison uses the same draw."""
    _check_resamples(resamples)
    if episodes < 1:
        raise StatsError(f"episodes = {episodes}: expected at least 1")
    return np.random.default_rng(seed).integers(0, episodes, size=(resamples, episodes))


def _percentiles(values: np.ndarray, level: float) -> tuple[float, float, int]:
    """(low, high, defined) of the finite entries of `values` (B,)."""
    finite = values[np.isfinite(values)]
    if finite.size < 2:
        return math.nan, math.nan, int(finite.size)
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(finite, [tail, 100.0 - tail])
    return float(low), float(high), int(finite.size)


def _pooled(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """sum(sums) / sum(counts) along the last axis; nan where the counts sum to 0."""
    total = counts.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, sums.sum(axis=-1) / np.where(total > 0, total, 1), np.nan)


def mean_interval(
    values, *, level: float = 0.95, resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> Interval:
    """The mean of per-episode values (episodes,) with its bootstrap percentile interval.

    Raises:
        StatsError: empty, non-vector or non-finite values; a bad level or resample count.
    """
    x = _vector("values", values)
    _check_level(level)
    means = x[resample_indices(x.size, resamples, seed)].mean(axis=1)
    low, high, defined = _percentiles(means, level)
    return Interval(float(x.mean()), low, high, level, defined)


def pooled_mean_interval(
    sums, counts, *, level: float = 0.95, resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> Interval:
    """The mean cost per handoff over a row's episodes, sum(sums) / sum(counts), with its cluster
    bootstrap percentile interval (episodes resampled, each with all its handoffs).

    Args:
        sums: (episodes,) each episode's summed handoff cost, >= 0.
        counts: (episodes,) each episode's handoff count, >= 0.

    Raises:
        StatsError: shapes differ or are empty, negative or non-finite values.
    """
    s, c = _vector("sums", sums, nonnegative=True), _vector("counts", counts, nonnegative=True)
    if s.shape != c.shape:
        raise StatsError(f"sums {s.shape} and counts {c.shape} differ in episodes")
    _check_level(level)
    idx = resample_indices(s.size, resamples, seed)
    low, high, defined = _percentiles(_pooled(s[idx], c[idx]), level)
    return Interval(float(_pooled(s, c)), low, high, level, defined)


def mcnemar_exact(success_a, success_b) -> float:
    """The exact two-sided McNemar p-value of paired outcomes (episodes,): with b episodes where
    only A succeeded and c where only B did, p = min(1, 2 P[X <= min(b, c)]) for X ~ Binomial(b +
    c, 1/2); 1.0 without discordant pairs.

    Raises:
        StatsError: empty or mismatched outcome vectors.
    """
    a, b = _outcomes("success_a", success_a), _outcomes("success_b", success_b)
    _same_episodes(a.size, b.size, None, None)
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, j) for j in range(min(only_a, only_b) + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def paired_success_difference(
    success_a, success_b, *, level: float = 0.95, resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> Interval:
    """SR_B - SR_A over paired episodes (episodes,) with its paired bootstrap percentile interval."""
    a, b = _outcomes("success_a", success_a), _outcomes("success_b", success_b)
    _same_episodes(a.size, b.size, None, None)
    _check_level(level)
    d = b.astype(np.float64) - a.astype(np.float64)
    diffs = d[resample_indices(d.size, resamples, seed)].mean(axis=1)
    low, high, defined = _percentiles(diffs, level)
    return Interval(float(d.mean()), low, high, level, defined)


def paired_ratio(
    sums_a, counts_a, sums_b, counts_b, *, level: float = 0.95, resamples: int = DEFAULT_RESAMPLES, seed: int = 0
) -> Interval:
    """The ratio of B's mean cost per handoff over A's (each sum(sums) / sum(counts), as
    `pooled_mean_interval`) with the paired cluster bootstrap interval of its logarithm, given as
    a ratio: the same episodes are drawn for both rows, each with all its handoffs. nan where a
    mean is zero or has no handoff.

    Args:
        sums_a, counts_a, sums_b, counts_b: (episodes,) per-episode summed costs (>= 0) and
            handoff counts of rows A and B, episode i of both being the same episode.

    Raises:
        StatsError: mismatched episode counts, negative or non-finite values.
    """
    sa, ca = _vector("sums_a", sums_a, nonnegative=True), _vector("counts_a", counts_a, nonnegative=True)
    sb, cb = _vector("sums_b", sums_b, nonnegative=True), _vector("counts_b", counts_b, nonnegative=True)
    if sa.shape != ca.shape or sb.shape != cb.shape:
        raise StatsError("each row's sums and counts must have one entry per episode")
    _same_episodes(sa.size, sb.size, None, None)
    _check_level(level)

    def log_ratio(mean_b: np.ndarray, mean_a: np.ndarray) -> np.ndarray:
        ok = (mean_a > 0) & (mean_b > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(ok, np.log(np.where(ok, mean_b, 1.0) / np.where(ok, mean_a, 1.0)), np.nan)

    idx = resample_indices(sa.size, resamples, seed)
    low, high, defined = _percentiles(log_ratio(_pooled(sb[idx], cb[idx]), _pooled(sa[idx], ca[idx])), level)
    estimate = float(_pooled(sb, cb) / _pooled(sa, ca)) if _pooled(sa, ca) > 0 and _pooled(sb, cb) > 0 else math.nan
    return Interval(estimate, math.exp(low), math.exp(high), level, defined)


def compare_paired(
    a: dict,
    b: dict,
    *,
    level: float = 0.95,
    resamples: int = DEFAULT_RESAMPLES,
    seed: int = 0,
) -> PairedComparison:
    """Row B against row A on the same episodes (`PairedComparison`).

    Args:
        a, b: each a mapping with "success" (episodes,) bool, "jump_sums", "trend_sums" and
            "counts" (episodes,) per-episode summed J_jump, J_trend (rad^2) and handoff counts,
            and optionally "seeds": one identity per episode (e.g. (seed, index) pairs), which
            must then agree between the rows.

    Raises:
        StatsError: the rows' episodes differ (count or seeds), missing keys, bad values.
    """
    keys = ("success", "jump_sums", "trend_sums", "counts")
    for name, row in (("a", a), ("b", b)):
        missing = [k for k in keys if k not in row]
        if missing:
            raise StatsError(f"row {name} lacks {missing}")
    _same_episodes(len(a["success"]), len(b["success"]), a.get("seeds"), b.get("seeds"))
    common = {"level": level, "resamples": resamples, "seed": seed}
    sa, sb = _outcomes("success_a", a["success"]), _outcomes("success_b", b["success"])
    return PairedComparison(
        episodes=int(sa.size),
        success_difference=paired_success_difference(sa, sb, **common),
        discordant=(int(np.sum(sa & ~sb)), int(np.sum(sb & ~sa))),
        mcnemar_p=mcnemar_exact(sa, sb),
        jump_ratio=paired_ratio(a["jump_sums"], a["counts"], b["jump_sums"], b["counts"], **common),
        trend_ratio=paired_ratio(a["trend_sums"], a["counts"], b["trend_sums"], b["counts"], **common),
    )
