"""The evaluation's statistics (bicpo_wbc.stats) against hand-computed cases, the seam ratio on
constructed command streams, and the named episode sets."""

import numpy as np
import pytest

from bicpo_wbc import stats
from bicpo_wbc.runtime.costs import CostError, seam_ratios, step_costs
from bicpo_wbc.stats import StatsError


def _row(success, jump_sums, trend_sums, counts, seeds=None):
    row = {"success": np.array(success, dtype=bool), "jump_sums": np.array(jump_sums, dtype=float),
           "trend_sums": np.array(trend_sums, dtype=float), "counts": np.array(counts, dtype=float)}  # fmt: skip
    if seeds is not None:
        row["seeds"] = seeds
    return row


@pytest.mark.parametrize(
    ("only_a", "only_b", "both", "neither", "expected"),
    [
        (1, 6, 3, 2, 2 * (1 + 7) / 2**7),  # 0.125
        (0, 5, 0, 4, 2 / 2**5),  # 0.0625
        (3, 3, 1, 1, 1.0),  # 2 P[X <= 3] for X ~ B(6, 1/2) = 84/64, capped
        (2, 8, 0, 0, 2 * (1 + 10 + 45) / 2**10),
        (0, 0, 4, 3, 1.0),  # no discordant pair
    ],
)
def test_mcnemar_exact_p_for_known_discordant_counts(only_a, only_b, both, neither, expected):
    a = [True] * only_a + [False] * only_b + [True] * both + [False] * neither
    b = [False] * only_a + [True] * only_b + [True] * both + [False] * neither
    assert stats.mcnemar_exact(a, b) == pytest.approx(expected, rel=1e-12)
    assert stats.mcnemar_exact(b, a) == pytest.approx(expected, rel=1e-12)  # two-sided


def test_identical_rows_give_a_difference_of_zero_and_ratios_of_one_exactly():
    rng = np.random.default_rng(3)
    counts = rng.integers(1, 30, size=25)
    row = _row(rng.random(25) < 0.6, rng.random(25) * counts * 1e-3, rng.random(25) * counts * 1e-4, counts)
    c = stats.compare_paired(row, row)
    assert c.episodes == 25 and c.discordant == (0, 0) and c.mcnemar_p == 1.0
    assert c.success_difference.as_list() == [0.0, 0.0, 0.0]
    assert c.jump_ratio.as_list() == [1.0, 1.0, 1.0] and c.trend_ratio.as_list() == [1.0, 1.0, 1.0]
    assert c.jump_ratio.resamples == stats.DEFAULT_RESAMPLES


def test_a_row_twice_another_on_every_episode_has_a_ratio_of_two_with_a_degenerate_interval():
    rng = np.random.default_rng(4)
    counts = rng.integers(1, 30, size=20)
    jump, trend = rng.random(20) * counts * 1e-3, rng.random(20) * counts * 1e-4
    a = _row(np.ones(20), jump, trend, counts)
    b = _row(np.ones(20), 2 * jump, 0.5 * trend, counts)
    c = stats.compare_paired(a, b)
    assert c.jump_ratio.as_list() == [2.0, 2.0, 2.0]
    assert c.trend_ratio.as_list() == [0.5, 0.5, 0.5]
    # not a ratio of the episodes' means: the pooled means per handoff differ from those
    mean_of_means = np.mean(2 * jump / counts) / np.mean(jump / counts)
    assert mean_of_means == pytest.approx(2.0)


def test_the_cost_ratio_is_of_means_per_handoff_over_resampled_episodes():
    # A: episode 0 has 1 handoff costing 1, episode 1 has 3 costing 3 in all; B doubles episode 1
    a = _row([True, True], [1.0, 3.0], [1.0, 1.0], [1, 3])
    b = _row([True, True], [1.0, 6.0], [1.0, 1.0], [1, 3])
    ratio = stats.paired_ratio(a["jump_sums"], a["counts"], b["jump_sums"], b["counts"])
    assert ratio.estimate == pytest.approx((7 / 4) / (4 / 4))  # not (1 + 2) / (1 + 1)
    # resamples hold episode 0 twice (ratio 1), episode 1 twice (ratio 2), or one of each (7/4)
    assert ratio.low == pytest.approx(1.0) and ratio.high == pytest.approx(2.0)


def test_the_bootstrap_interval_holds_the_estimate_and_shrinks_with_more_episodes():
    rng = np.random.default_rng(5)
    widths = []
    for n in (10, 40, 160, 640):
        values = rng.exponential(2e-3, size=n)
        interval = stats.mean_interval(values)
        assert interval.low <= interval.estimate <= interval.high
        assert interval.estimate == pytest.approx(values.mean())
        counts = rng.integers(1, 20, size=n)
        pooled = stats.pooled_mean_interval(values * counts, counts)
        assert pooled.low <= pooled.estimate <= pooled.high
        widths.append((interval.high - interval.low, pooled.high - pooled.low))
    widths = np.array(widths)
    assert np.all(np.diff(widths, axis=0) < 0), widths


def test_the_paired_success_difference_and_its_interval():
    a = [True] * 10 + [False] * 10
    b = [True] * 16 + [False] * 4
    d = stats.paired_success_difference(a, b)
    assert d.estimate == pytest.approx(0.3)
    assert d.low <= 0.3 <= d.high and d.low > 0  # B wins on 6 episodes and never loses
    # pairing matters: the same success rates, unpaired (B's wins on A's successes), vary more
    crossed = stats.paired_success_difference(a, [False] * 4 + [True] * 16)
    assert crossed.estimate == pytest.approx(0.3) and crossed.high - crossed.low > d.high - d.low


def test_the_intervals_are_reproducible_and_follow_the_seed():
    values = np.random.default_rng(6).random(30)
    one, two = stats.mean_interval(values, seed=1), stats.mean_interval(values, seed=1)
    assert one == two
    assert stats.mean_interval(values, seed=2) != one
    assert stats.resample_indices(30, 5, seed=1).shape == (5, 30)


def test_a_zero_cost_row_has_no_ratio():
    a = _row([True, False], [0.0, 0.0], [0.0, 0.0], [2, 3])
    b = _row([True, False], [1.0, 1.0], [1.0, 1.0], [2, 3])
    ratio = stats.compare_paired(a, b).jump_ratio
    assert np.isnan(ratio.estimate) and np.isnan(ratio.low) and ratio.resamples == 0


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: stats.mcnemar_exact([True, False], [True]), "2 episodes against 1"),
        (lambda: stats.mcnemar_exact([], []), "non-empty vector"),
        (lambda: stats.mcnemar_exact([0.5, 1.0], [1, 0]), "booleans"),
        (lambda: stats.mean_interval([1.0, np.nan]), "non-finite"),
        (lambda: stats.mean_interval([1.0, 2.0], level=1.5), "level 1.5"),
        (lambda: stats.mean_interval([1.0, 2.0], resamples=0), "resamples = 0"),
        (lambda: stats.pooled_mean_interval([1.0, 2.0], [1.0]), "differ in episodes"),
        (lambda: stats.pooled_mean_interval([1.0, -2.0], [1.0, 1.0]), "negative"),
        (lambda: stats.paired_ratio([1.0], [1.0], [1.0, 1.0], [1.0, 1.0]), "1 episodes against 2"),
        (
            lambda: stats.compare_paired(_row([1], [1], [1], [1], [(0, 0)]), _row([1], [1], [1], [1], [(1000, 0)])),
            "episode seeds differ",
        ),
        (lambda: stats.compare_paired(_row([1], [1], [1], [1], [(0, 0)]), _row([1], [1], [1], [1])), "one row only"),
        (lambda: stats.compare_paired({"success": [True]}, _row([1], [1], [1], [1])), "lacks"),
    ],
)
def test_bad_input_raises_a_stats_error(call, message):
    with pytest.raises(StatsError, match=message):
        call()


W = np.array([1.0, 4.0])


def test_a_constant_velocity_stream_has_seams_of_exactly_one():
    velocity = np.array([0.25, -0.5])  # dyadic: every difference is exact
    commands = np.zeros((40, 2))  # the setpoint held until the first chunk takes over at cycle 5
    commands[5:] = (np.arange(35)[:, None] + 1) * velocity
    ratios = seam_ratios(commands, [5, 13, 21, 29], W)
    assert ratios.tolist() == [1.0, 1.0, 1.0, 1.0]


def test_the_seam_ratio_is_the_jump_over_the_mean_interior_step():
    velocity = np.array([0.25, 0.5])
    steps = np.tile(velocity, (30, 1))
    steps[10] *= 2  # the handoff at cycle 11 jumps two steps: J = 4 steps' cost
    steps[20] *= 0  # the handoff at cycle 21 repeats the command: J = 0
    steps[14] *= 3  # an interior step three times as long
    commands = np.vstack([np.zeros(2), np.cumsum(steps, axis=0)])
    step = 0.25**2 + 4 * 0.5**2
    np.testing.assert_allclose(step_costs(commands, W)[[10, 14, 20]], [4 * step, 9 * step, 0.0])
    # the interior steps: t in 12..30 except t = 21, of which t = 15 costs 9 steps, the rest one
    interior = (17 * step + 9 * step) / 18
    np.testing.assert_allclose(seam_ratios(commands, [11, 21], W), [4 * step / interior, 0.0])


def test_seams_of_a_stream_without_interior_motion():
    held = np.zeros((10, 2))
    held[6:] = 1.0  # one handoff moves, the rest holds
    assert seam_ratios(held, [6], W).tolist() == [np.inf]
    assert seam_ratios(np.zeros((10, 2)), [6], W).tolist() == [1.0]
    assert np.isnan(seam_ratios(np.zeros((3, 2)), [1, 2], W)).all()  # no interior step at all
    assert seam_ratios(np.zeros((3, 2)), np.zeros(0, dtype=int), W).shape == (0,)
    assert step_costs(np.zeros((0, 2)), W).shape == (0,)
    with pytest.raises(CostError, match="expected \\(T, 2\\)"):
        step_costs(np.zeros((4, 3)), W)


@pytest.mark.parametrize(
    ("cycles", "message"),
    [([0], "within 1..9"), ([10], "within 1..9"), ([5, 5], "increase strictly"), ([2.5], "vector of ints")],
)
def test_bad_handoff_cycles_raise(cycles, message):
    with pytest.raises(CostError, match=message):
        seam_ratios(np.zeros((10, 2)), np.array(cycles), W)


def test_the_named_episode_sets_are_disjoint():
    from itertools import combinations

    from bicpo_wbc.evaluate import SEED_SETS, EvaluationError, seed_set

    assert sorted(SEED_SETS) == ["dev", "held-out", "preference", "test"]
    assert len({seed_set(name) for name in SEED_SETS}) == 4
    # episode i of a set draws from default_rng((seed, i)): no episode of one set is one of another
    first = {name: {tuple(np.random.default_rng([seed, i]).integers(0, 2**63, size=2)) for i in range(500)}
             for name, seed in SEED_SETS.items()}  # fmt: skip
    assert all(len(episodes) == 500 for episodes in first.values())
    assert not any(first[a] & first[b] for a, b in combinations(SEED_SETS, 2))
    with pytest.raises(EvaluationError, match="seed set 'val'"):
        seed_set("val")
