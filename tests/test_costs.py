"""Continuation costs (eq:preference_cost) against hand-computed values."""

import numpy as np
import pytest

from bicpo_wbc.runtime.costs import CostError, continuation_costs, prefer

W = np.array([1.0, 4.0])
OUTGOING = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.1]])  # u_{r+k-2} = (0.1, 0), u_{r+k-1} = (0.2, 0.1)


def test_costs_match_hand_computed_values():
    a0 = np.array([0.4, 0.1])
    costs = continuation_costs(a0, OUTGOING, W, lambda_jump=2.0, lambda_trend=0.5)
    # step = (0.2, 0.0); jump = 1*0.04 + 4*0 = 0.04
    # previous step = (0.1, 0.1); trend = 1*(0.1)^2 + 4*(-0.1)^2 = 0.05
    assert costs.jump == pytest.approx(0.04)
    assert costs.trend == pytest.approx(0.05)
    assert costs.total == pytest.approx(2.0 * 0.04 + 0.5 * 0.05)


def test_a_candidate_continuing_the_trend_has_zero_trend_cost():
    costs = continuation_costs(np.array([0.3, 0.2]), OUTGOING, W)
    assert costs.trend == pytest.approx(0.0, abs=1e-15)
    assert costs.jump == pytest.approx(0.01 + 4 * 0.01)


def test_costs_are_vectorized_over_candidates():
    candidates = np.array([[0.2, 0.1], [0.3, 0.2], [0.4, 0.1]])
    costs = continuation_costs(candidates, OUTGOING, W)
    np.testing.assert_allclose(costs.jump, [0.0, 0.05, 0.04], atol=1e-15)
    np.testing.assert_allclose(costs.trend, [0.01 + 0.04, 0.0, 0.05], atol=1e-15)
    per_candidate = continuation_costs(candidates, np.broadcast_to(OUTGOING, (3, 3, 2)), W)
    np.testing.assert_allclose(per_candidate.total, costs.total)


def test_channel_scales_weight_each_channel():
    costs = continuation_costs(np.array([0.2, 0.2]), OUTGOING, np.array([0.0, 10.0]))
    assert costs.jump == pytest.approx(10 * 0.01)


@pytest.mark.parametrize(
    ("a0", "outgoing", "scales", "message"),
    [
        (np.zeros(2), OUTGOING[:1], W, "k = 1"),
        (np.zeros(3), OUTGOING, W, "first_commands have shape"),
        (np.array([np.nan, 0.0]), OUTGOING, W, "non-finite"),
        (np.zeros(2), OUTGOING, np.array([1.0, -1.0]), "non-negative"),
        (np.zeros((4, 2)), np.zeros((3, 3, 2)), W, "batch shape"),
    ],
)
def test_bad_input_raises(a0, outgoing, scales, message):
    with pytest.raises(CostError, match=message):
        continuation_costs(a0, outgoing, scales)


def test_preference_respects_the_margin_threshold():
    assert prefer(0.10, 0.30, threshold=0.05).preferred == 0
    pref = prefer(0.30, 0.10, threshold=0.05)
    assert (pref.preferred, pref.rejected) == (1, 0)
    assert pref.margin == pytest.approx(0.20)
    assert prefer(0.10, 0.14, threshold=0.05) is None
    with pytest.raises(CostError):
        prefer(np.inf, 0.1, threshold=0.0)
