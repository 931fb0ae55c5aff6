"""Finished episodes on disk: a second evaluation loads them instead of running them, returns
the same numbers, and runs anew what the store's key says differs."""

import json
import shutil

import pytest

from bicpo_wbc import episode_store, evaluate
from bicpo_wbc.episode_store import EpisodeStore, source_digest
from bicpo_wbc.evaluate import Method, Setting, evaluate_settings
from bicpo_wbc.run import shipped_bundles
from test_parallel_eval import _assert_identical

pytestmark = pytest.mark.slow
KWARGS = dict(episodes=2, seed=3, progress=False, max_seconds=1.0)


def _refuse_to_run(job, *args, **kwargs):
    raise AssertionError(f"episode {job.index} of {job.setting.method.name} ran again")


def test_stored_episodes_are_loaded_not_run_and_give_the_same_numbers(tmp_path, monkeypatch):
    bundle = shipped_bundles("panda") / "flow-matching"
    settings = [Setting(Method("flow matching", bundle), "4"), Setting(Method("blend", bundle, "blend"), "4")]
    plain = evaluate_settings(settings, "panda", **KWARGS)
    store = EpisodeStore(tmp_path / "store")
    stored = evaluate_settings(settings, "panda", store=store, **KWARGS)
    assert len(list((tmp_path / "store").glob("*.pkl"))) == 4
    assert not list((tmp_path / "store").glob("*.tmp"))
    monkeypatch.setattr(evaluate, "_run_job", _refuse_to_run)
    loaded = evaluate_settings(settings, "panda", store=store, **KWARGS)
    _assert_identical(plain, stored)
    _assert_identical(plain, loaded)
    # a renamed row runs the same episodes: it is found under the same key
    renamed = [Setting(Method("renamed", bundle), "4")]
    assert evaluate_settings(renamed, "panda", store=store, **KWARGS)[0].jump == plain[0].jump
    # another delay, episode set or bundle is another episode: it runs
    for other, kwargs in (([Setting(Method("flow matching", bundle), "3")], KWARGS), (settings[:1], {**KWARGS, "seed": 4}),
                          ([Setting(Method("rtc", shipped_bundles("panda") / "rtc"), "4")], KWARGS)):  # fmt: skip
        with pytest.raises(AssertionError, match="ran again"):
            evaluate_settings(other, "panda", store=store, **kwargs)


def test_the_key_follows_the_bundle_files_and_the_code(tmp_path, monkeypatch):
    copy = tmp_path / "flow-matching"
    shutil.copytree(shipped_bundles("panda") / "flow-matching", copy)
    store = EpisodeStore(tmp_path / "store")
    job = evaluate._EpisodeJob(Setting(Method("fm", copy), "4"), "panda", 3, 0, 1.0)
    first = store.key(job)
    assert store.key(job) == first and len(first) == 64
    (copy / "preference.json").write_text("{}")  # the report changes nothing the bundle samples
    episode_store._bundle_digest.cache_clear()
    assert store.key(job) == first
    meta = json.loads((copy / "bundle.json").read_text())
    (copy / "bundle.json").write_text(json.dumps({**meta, "touched": 1}))
    episode_store._bundle_digest.cache_clear()
    edited_bundle = store.key(job)
    assert edited_bundle != first
    monkeypatch.setattr(episode_store, "source_digest", lambda: "other code")
    assert store.key(job) != edited_bundle
    assert len(source_digest()) == 64
