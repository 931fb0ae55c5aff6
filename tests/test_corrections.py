"""Correction episodes: who drives when, what is labelled, and which policies may drive."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bicpo_wbc.corrections import CorrectionError, TakeoverSource, correction_episode
from bicpo_wbc.episode_store import EpisodeStore

PANDA = Path(__file__).resolve().parents[1] / "bicpo_wbc" / "checkpoints" / "panda"


class Counting:
    """A chunk source stub: returns `value`, remembers the cycles it was asked at."""

    def __init__(self, value: float):
        self.value, self.cycles = value, []

    def __call__(self, request):
        self.cycles.append(request.cycle)
        return np.full((4, 2), self.value)


def test_the_policy_drives_the_first_requests_and_the_expert_every_later_one():
    policy, expert, made = Counting(0.0), Counting(1.0), []
    source = TakeoverSource(policy, lambda: made.append(expert) or expert, takeover=2)
    chunks = [source(SimpleNamespace(cycle=8 * i, delay=3 + i % 2)) for i in range(5)]
    assert [c[0, 0] for c in chunks] == [0.0, 0.0, 1.0, 1.0, 1.0]
    assert policy.cycles == [0, 8] and expert.cycles == [16, 24, 32] and len(made) == 1
    assert source.labelled_from == 16 + 3  # the expert's first chunk takes control at r + k
    with pytest.raises(CorrectionError, match="takeover = 0"):
        TakeoverSource(policy, lambda: expert, takeover=0)


def test_a_correction_episode_labels_the_expert_cycles_after_the_policys():
    episode = correction_episode(PANDA / "bicpo-imitation", seed=3, takeover=3)
    assert episode is not None
    assert 3 * 8 + 3 <= episode.labelled_from <= 3 * 8 + 5  # the expert's first request at cycle 24, k in {3, 4, 5}
    assert episode.labelled_from < episode.length
    episode.validate()


def test_only_handoff_aligned_policies_drive_corrections():
    with pytest.raises(CorrectionError, match="'request'-aligned"):
        correction_episode(PANDA / "flow-matching", seed=3, takeover=2)


def test_each_round_of_corrections_records_scenes_of_its_own(monkeypatch):
    import bicpo_wbc.corrections as corrections

    jobs = {}

    def fake_generate(make, round_jobs, workers, store):
        jobs[len(jobs)] = round_jobs
        return [None, SimpleNamespace(success=False), SimpleNamespace(success=True)]

    monkeypatch.setattr(corrections, "generate_episodes", fake_generate)
    kept = corrections.record_corrections("b", 4, seed=0, max_takeover=6, workers=1)
    corrections.record_corrections("b", 4, seed=0, max_takeover=6, workers=1, first=4)
    assert len(kept) == 1 and kept[0].success  # only the episodes the expert finished
    seeds = [[job.seed for job in jobs[r]] for r in (0, 1)]
    assert seeds[1] == [s + 4 for s in seeds[0]] and not set(seeds[0]) & set(seeds[1])
    assert all(1 <= job.takeover <= 6 for r in (0, 1) for job in jobs[r])
    with pytest.raises(CorrectionError, match="first = -1"):
        corrections.record_corrections("b", 4, seed=0, max_takeover=6, workers=1, first=-1)


@pytest.mark.slow
def test_a_round_of_corrections_kept_in_a_store_is_loaded_again_not_recorded(tmp_path, monkeypatch):
    import bicpo_wbc.corrections as corrections

    store = EpisodeStore(tmp_path / "store")
    kwargs = dict(seed=0, max_takeover=2, workers=1, first=3)
    recorded = corrections.record_corrections(PANDA / "bicpo-imitation", 2, store=store, **kwargs)
    assert len(list((tmp_path / "store").glob("*.pkl"))) == 2

    def refuse(job):
        raise AssertionError(f"correction episode {job.seed} recorded again")

    monkeypatch.setattr(corrections, "_correction", refuse)
    loaded = corrections.record_corrections(PANDA / "bicpo-imitation", 2, store=store, **kwargs)
    assert [e.seed for e in loaded] == [e.seed for e in recorded]
    for a, b in zip(loaded, recorded):
        np.testing.assert_array_equal(a.action, b.action)
        assert a.labelled_from == b.labelled_from
    with pytest.raises(AssertionError, match="recorded again"):  # another round's scenes are not in the store
        corrections.record_corrections(PANDA / "bicpo-imitation", 2, store=store, **{**kwargs, "first": 5})
