"""The offline request-level measure: common noise makes a policy against itself exactly 1, a
changed policy moves the ratio, the seam ratio is J_jump over the chunk's own steps, and the
comparison refuses what it cannot compare."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from test_candidates import TINY, synthetic_requests, tight_normalizer

from bicpo_wbc.offline import (
    OfflineError,
    RequestScores,
    compare_offline,
    pair_energies,
    score_requests,
    seam_ratio,
)
from bicpo_wbc.runtime.features import PairLayout
from bicpo_wbc.train.candidates import CandidateConfig, build_preference_pairs
from bicpo_wbc.train.imitation import make_policy
from controllers.ik import ChunkIK

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def setup(panda):
    from bicpo_wbc.train.imitation import suite_tokenizer

    torch.manual_seed(0)
    tokenizer = suite_tokenizer("panda")
    policy = make_policy("bicpo", panda, PairLayout(), tokenizer, TINY)
    requests = synthetic_requests(panda, PairLayout(), tokenizer.vocab_size, R=6)
    requests = dataclasses.replace(requests, episode=np.array([0, 0, 1, 1, 2, 2]))
    return policy, requests, ChunkIK(panda), tight_normalizer(panda)


def test_seam_ratio_divides_the_jump_by_the_chunks_own_steps():
    targets = np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]])  # steps of 0.01 rad^2
    assert seam_ratio(0.02, targets, np.ones(2)) == pytest.approx(2.0)
    assert seam_ratio(0.02, targets, np.array([0.0, 1.0])) == math.inf  # the moving channel has no weight
    assert seam_ratio(0.0, targets[:1].repeat(3, 0), np.ones(2)) == 1.0


def test_a_policy_against_itself_is_exactly_one_and_a_changed_one_is_not(setup):
    policy, requests, ik, normalizer = setup
    scores = score_requests(policy, requests, ik, normalizer, samples=3, seed=4)
    assert scores.jump.shape == (6, 3) and scores.valid.all()
    again = score_requests(policy, requests, ik, normalizer, samples=3, seed=4)
    same = compare_offline(scores, again, requests.episode, resamples=200)
    assert same.jump_ratio.estimate == 1.0 and same.trend_ratio.estimate == 1.0
    assert same.requests == 6 and same.episodes == 3
    assert same.reference == same.policy
    picked = [scores.jump[r, np.argmin(scores.jump[r] + scores.trend[r])] for r in range(6)]  # best of 3 by J_cont
    assert same.reference.best_of_jump == pytest.approx(np.mean(picked), rel=1e-12)
    assert same.reference.best_of_jump < same.reference.jump + same.reference.trend
    other = score_requests(policy, requests, ik, normalizer, samples=3, seed=5)  # other noise
    assert compare_offline(scores, other, requests.episode, resamples=200).jump_ratio.estimate != 1.0


def test_the_comparison_keeps_only_requests_both_policies_answered(setup):
    policy, requests, ik, normalizer = setup
    scores = score_requests(policy, requests, ik, normalizer, samples=2, seed=0)
    dropped = dataclasses.replace(scores, valid=scores.valid.copy())
    dropped.valid[0] = False  # the executor would have dropped both of request 0's chunks
    result = compare_offline(scores, dropped, requests.episode, resamples=200)
    assert result.requests == 5 and result.policy.valid == pytest.approx(10 / 12)
    nothing = dataclasses.replace(scores, valid=np.zeros_like(scores.valid))
    with pytest.raises(OfflineError, match="no request"):
        compare_offline(scores, nothing, requests.episode)
    with pytest.raises(OfflineError, match="expected the same"):
        compare_offline(scores, RequestScores(*(a[:, :1] for a in dataclasses.astuple(scores))), requests.episode)


def test_pair_energies_are_those_of_the_sampler_times(setup):
    policy, requests, ik, normalizer = setup
    pairs = build_preference_pairs(policy, requests, ik, normalizer, CandidateConfig(candidates=4, margin=1e-9))
    assert len(pairs) > 0
    plus, minus = pair_energies(policy, pairs, requests, draws=4)
    assert plus == pair_energies(policy, pairs, requests, draws=4)[0] and plus > 0 and minus > 0
    # with the same draws at the sampler's times, the pairs' own reference energies are of the same scale
    assert 0.2 < plus / float(np.mean(pairs.preferred_energy)) < 5


def test_a_request_from_an_unsafe_handoff_state_has_no_valid_sample(setup, monkeypatch):
    from bicpo_wbc import offline
    from controllers.safety import InvalidSeedError

    policy, requests, ik, normalizer = setup
    mapped = offline.map_candidate

    def unsafe_first(ik, requests, request, chunk, normalizer, **kwargs):
        if request == 0:
            raise InvalidSeedError("seed brings a checked geom pair too close")
        return mapped(ik, requests, request, chunk, normalizer, **kwargs)

    monkeypatch.setattr(offline, "map_candidate", unsafe_first)
    scores = score_requests(policy, requests, ik, normalizer, samples=2, seed=0)
    assert not scores.valid[0].any() and scores.valid[1:].all() and np.isnan(scores.jump[0]).all()


def test_unbounded_scores_map_without_the_stream_bound(setup, panda):
    """Under the policies' IK (stream bound on), `bounded=False` scores the IK's own path: at
    least one a_0 differs from the bounded one, and without a bound configured both agree."""
    from bicpo_wbc.runtime.source import policy_ik_config

    policy, requests, plain_ik, normalizer = setup
    ik = ChunkIK(panda, policy_ik_config("panda"))
    bounded = score_requests(policy, requests, ik, normalizer, samples=3, seed=4)
    free = score_requests(policy, requests, ik, normalizer, samples=3, seed=4, bounded=False)
    both = bounded.valid & free.valid
    assert both.any() and not np.allclose(bounded.jump[both], free.jump[both])
    plain = score_requests(policy, requests, plain_ik, normalizer, samples=3, seed=4)
    plain_free = score_requests(policy, requests, plain_ik, normalizer, samples=3, seed=4, bounded=False)
    np.testing.assert_array_equal(plain.jump, plain_free.jump)
