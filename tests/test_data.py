"""Dataset storage: exact round trip, subsets, the earlier layout, statistics, (r, k) pairs.

The LeRobot v3.0 layout itself is held in tests/test_lerobot_format.py."""

import dataclasses
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bicpo_wbc.episode_store import EpisodeStore
from bicpo_wbc.data import (
    DatasetError,
    Episode,
    LegacyDatasetWarning,
    generate_episodes,
    load_dataset,
    main,
    request_pairs,
    rewrite_dataset,
    write_dataset,
)


def make_synthetic_episode(seed: int, n: int = 3, length: int = 12) -> Episode:
    """Module level, so worker processes can run it."""
    rng = np.random.default_rng(seed)
    action = np.cumsum(rng.normal(size=(length, n)), axis=0)
    return Episode(
        instruction=["pick up the red block", "push the blue block to the left"][seed % 2],
        state=rng.normal(size=(length, 2 * n)).astype(np.float32),
        objects=rng.normal(size=(length, 4)).astype(np.float32),
        action=action,
        task_action=rng.normal(size=(length, 5)),
        servo_q=action + 1e-3,
        servo_v=rng.normal(size=(length, n)),
        servo_a=rng.normal(size=(length, n)),
        servo_command=np.vstack([action[:1], action[:-1]]),
        success=bool(seed % 3),
        seed=seed,
    )


def test_round_trip_is_exact(tmp_path):
    episodes = [make_synthetic_episode(s) for s in range(4)]
    root = write_dataset(tmp_path / "ds", episodes, robot="panda", fps=20.0)
    dataset = load_dataset(root)
    assert dataset.robot == "panda" and dataset.indices == (0, 1, 2, 3)
    for original, loaded in zip(episodes, dataset.episodes):
        assert loaded.instruction == original.instruction and loaded.success == original.success
        assert loaded.seed == original.seed
        for name, value in original.columns().items():
            assert loaded.columns()[name].dtype == value.dtype
            np.testing.assert_array_equal(loaded.columns()[name], value)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4 and info["total_frames"] == 48 and info["total_tasks"] == 2
    assert info["features"]["action"] == {"dtype": "float64", "shape": [3], "names": None}
    table = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    rows = np.flatnonzero(table.column("episode_index").to_numpy() == 2)
    assert table.column("index").to_numpy()[rows].tolist() == list(range(24, 36))
    tasks = pq.read_table(root / "meta" / "tasks.parquet").column("task").to_pylist()
    assert tasks[table.column("task_index")[int(rows[0])].as_py()] == episodes[2].instruction


def test_a_subset_of_episodes_loads_in_the_order_asked(tmp_path):
    episodes = [make_synthetic_episode(s) for s in range(5)]
    root = write_dataset(tmp_path / "ds", episodes, robot="panda", fps=20.0, data_files_size_in_mb=0.004)
    subset = load_dataset(root, episodes=[3, 0])
    assert subset.indices == (3, 0)
    np.testing.assert_array_equal(subset.episodes[0].servo_v, episodes[3].servo_v)
    np.testing.assert_array_equal(subset.episodes[1].action, episodes[0].action)
    with pytest.raises(DatasetError, match=r"episodes \[7\] asked for, the dataset has episodes 0..4"):
        load_dataset(root, episodes=[1, 7])


def test_the_first_labelled_cycle_round_trips_and_old_records_read_as_zero(tmp_path):
    episodes = [dataclasses.replace(make_synthetic_episode(0), labelled_from=5), make_synthetic_episode(1)]
    root = write_dataset(tmp_path / "ds", episodes, robot="panda", fps=20.0)
    assert [e.labelled_from for e in load_dataset(root).episodes] == [5, 0]
    old = write_legacy_dataset(tmp_path / "old", episodes, labelled_from=False)  # no labelled_from column
    with pytest.warns(LegacyDatasetWarning):
        assert [e.labelled_from for e in load_dataset(old).episodes] == [0, 0]
    with pytest.raises(DatasetError, match="labelled_from = 12"):
        write_dataset(tmp_path / "bad", [dataclasses.replace(episodes[1], labelled_from=12)], robot="panda", fps=20.0)


def write_legacy_dataset(root, episodes, *, labelled_from=True):
    """The layout this package wrote before LeRobot's v3.0 (codebase_version "v2.1"): one
    parquet file per episode, JSON-lines metadata, the object tokens as observation.objects."""
    (root / "meta").mkdir(parents=True)
    tasks = sorted({e.instruction for e in episodes})
    records, index = [], 0
    for e, episode in enumerate(episodes):
        columns = dict(episode.columns())
        columns["observation.objects"] = columns.pop("observation.environment_state")
        table = {name: pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), v.shape[1]) for name, v in columns.items()}
        t = episode.length
        table["timestamp"] = pa.array((np.arange(t) / 20.0).astype(np.float32))
        table["frame_index"] = pa.array(np.arange(t))
        table["episode_index"] = pa.array(np.full(t, e))
        table["index"] = pa.array(np.arange(index, index + t))
        table["task_index"] = pa.array(np.full(t, tasks.index(episode.instruction)))
        path = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(table), path)
        index += t
        record = {"episode_index": e, "tasks": [episode.instruction], "length": t, "success": episode.success,
                  "seed": episode.seed}  # fmt: skip
        if labelled_from:
            record["labelled_from"] = episode.labelled_from
        records.append(record)
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks)))
    info = {"codebase_version": "v2.1", "robot_type": "panda", "fps": 20.0, "total_episodes": len(episodes),
            "total_frames": index, "total_tasks": len(tasks), "chunks_size": 1000,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "features": {name: {"dtype": str(v.dtype), "shape": [v.shape[1]]} for name, v in columns.items()}}  # fmt: skip
    (root / "meta" / "info.json").write_text(json.dumps(info))
    dataset_stats = {name: {"mean": [0.0], "std": [1.0]} for name in columns}
    (root / "meta" / "stats.json").write_text(json.dumps(dataset_stats))
    return root


def test_datasets_in_the_earlier_layout_still_load_and_rewrite_as_v3(tmp_path, capsys):
    episodes = [dataclasses.replace(make_synthetic_episode(0), labelled_from=3), make_synthetic_episode(1)]
    old = write_legacy_dataset(tmp_path / "old", episodes)
    with pytest.warns(LegacyDatasetWarning, match="python -m bicpo_wbc.data rewrite"):
        legacy = load_dataset(old)
    for original, loaded in zip(episodes, legacy.episodes):
        for name, value in original.columns().items():
            np.testing.assert_array_equal(loaded.columns()[name], value)
    main(["rewrite", str(old), "--out", str(tmp_path / "new")])
    assert "2 episodes, 24 frames, v3.0" in capsys.readouterr().out
    rewrite_dataset(old)  # in place: the per-episode files and JSON-lines metadata go
    for root in (tmp_path / "new", old):
        assert json.loads((root / "meta" / "info.json").read_text())["codebase_version"] == "v3.0"
        assert [p.name for p in sorted(root.glob("data/*/*.parquet"))] == ["file-000.parquet"]
        assert not list(root.glob("meta/*.jsonl"))
        rewritten = load_dataset(root)
        assert [e.labelled_from for e in rewritten.episodes] == [3, 0]
        for original, loaded in zip(episodes, rewritten.episodes):
            for name, value in original.columns().items():
                np.testing.assert_array_equal(loaded.columns()[name], value)


def test_feature_names_are_declared_and_checked(tmp_path):
    labels = ["joint1", "joint2", "finger"]
    root = write_dataset(tmp_path / "ds", [make_synthetic_episode(0)], robot="panda", fps=20.0, names={"action": labels})
    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    assert features["action"]["names"] == labels and features["servo.q"]["names"] is None
    with pytest.raises(DatasetError, match="names for 'servo.q': 2 labels"):
        write_dataset(tmp_path / "bad", [make_synthetic_episode(0)], robot="panda", fps=20.0, names={"servo.q": labels[:2]})


def test_statistics_are_computed_over_every_frame(tmp_path):
    episodes = [make_synthetic_episode(s) for s in range(3)]
    dataset = load_dataset(write_dataset(tmp_path / "ds", episodes, robot="panda", fps=20.0))
    actions = np.concatenate([e.action for e in episodes])
    np.testing.assert_allclose(dataset.stats["action"]["mean"], actions.mean(axis=0))
    np.testing.assert_allclose(dataset.stats["action"]["std"], actions.std(axis=0))
    np.testing.assert_allclose(dataset.stats["action"]["max"], actions.max(axis=0))


def test_request_pairs_rebuild_state_outgoing_and_target(tmp_path):
    episode = make_synthetic_episode(0)
    dataset = load_dataset(write_dataset(tmp_path / "ds", [episode], robot="panda", fps=20.0))
    pairs = list(request_pairs(dataset, horizon=4, delays=(3,), history=2))
    assert [p.request for p in pairs] == list(range(9))
    pair = pairs[5]
    np.testing.assert_array_equal(pair.servo[0], episode.servo_q[5])
    np.testing.assert_array_equal(pair.servo[3], episode.servo_command[5])
    np.testing.assert_array_equal(pair.outgoing, episode.action[5:8])
    np.testing.assert_array_equal(pair.target, episode.action[8:12])
    np.testing.assert_array_equal(pair.history, episode.action[3:5])
    last = pairs[-1]  # r = 8: target cycles 11..14, past the end -> the last action held
    np.testing.assert_array_equal(last.target, episode.action[[11, 11, 11, 11]])
    np.testing.assert_array_equal(pairs[0].history, np.repeat(episode.servo_q[:1], 2, axis=0))


def test_parallel_generation_is_in_seed_order(tmp_path):
    seeds = [5, 1, 4, 2]
    parallel = generate_episodes(make_synthetic_episode, seeds, workers=2, progress=False)
    assert [e.seed for e in parallel] == seeds
    serial = generate_episodes(make_synthetic_episode, seeds, workers=1, progress=False)
    for a, b in zip(parallel, serial):
        np.testing.assert_array_equal(a.action, b.action)


@dataclasses.dataclass(frozen=True)
class SyntheticJob:
    """A store job for `make_synthetic_episode`; seed 0 keeps nothing (None)."""

    seed: int

    def stored_as(self, digest) -> dict:
        return {"synthetic": self.seed}


RAN: list[int] = []
STOP_AT: set[int] = set()


def _synthetic_or_stop(job: SyntheticJob) -> Episode | None:
    if job.seed in STOP_AT:
        raise KeyboardInterrupt
    RAN.append(job.seed)
    return None if job.seed == 0 else make_synthetic_episode(job.seed)


def test_an_interrupted_generation_resumes_from_its_store_with_the_same_episodes(tmp_path):
    jobs = [SyntheticJob(s) for s in (5, 0, 4, 2, 7)]
    store = EpisodeStore(tmp_path / "store")
    RAN.clear()
    STOP_AT.add(4)  # the first run is stopped at seed 4
    with pytest.raises(KeyboardInterrupt):
        generate_episodes(_synthetic_or_stop, jobs, workers=1, progress=False, store=store)
    assert [store.has(j) for j in jobs] == [True, True, False, False, False]
    STOP_AT.clear()
    RAN.clear()
    resumed = generate_episodes(_synthetic_or_stop, jobs, workers=1, progress=False, store=store)
    assert RAN == [4, 2, 7]  # the kept episodes (the None of seed 0 too) were loaded, not run
    assert resumed[1] is None and [e.seed for e in resumed if e is not None] == [5, 4, 2, 7]
    for got, want in zip([resumed[i] for i in (0, 2, 3, 4)], [make_synthetic_episode(s) for s in (5, 4, 2, 7)]):
        np.testing.assert_array_equal(got.action, want.action)
    RAN.clear()
    again = generate_episodes(_synthetic_or_stop, jobs, workers=2, progress=False, store=store)
    assert RAN == [] and [e is None for e in again] == [e is None for e in resumed]


def test_bad_datasets_name_the_file(tmp_path):
    with pytest.raises(DatasetError, match="info.json: missing"):
        load_dataset(tmp_path / "absent")
    root = write_dataset(tmp_path / "ds", [make_synthetic_episode(0)], robot="panda", fps=20.0)
    (root / "data" / "chunk-000" / "file-000.parquet").write_bytes(b"not parquet")
    with pytest.raises(DatasetError, match=r"file-000.parquet: cannot read episodes \[0\]"):
        load_dataset(root)
    broken = make_synthetic_episode(1)
    broken.action[2, 0] = np.nan
    with pytest.raises(DatasetError, match="action has non-finite"):
        write_dataset(tmp_path / "bad", [broken], robot="panda", fps=20.0)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "codebase_version": "v4.0"}))
    with pytest.raises(DatasetError, match="codebase_version 'v4.0', expected 'v3.0'"):
        load_dataset(root)


def test_frames_that_disagree_with_the_episode_metadata_are_refused(tmp_path):
    root = write_dataset(tmp_path / "ds", [make_synthetic_episode(0), make_synthetic_episode(1)], robot="panda", fps=20.0)
    path = root / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)  # the last frame of episode 1 lost
    with pytest.raises(DatasetError, match="episode 1 has 11 frames .* expected 12 with index 12..23"):
        load_dataset(root)


def test_a_rewrite_leaves_no_file_of_the_earlier_dataset_behind(tmp_path):
    root = write_dataset(tmp_path / "ds", [make_synthetic_episode(s) for s in range(4)], robot="panda", fps=20.0,
                         data_files_size_in_mb=0.004)  # fmt: skip
    assert len(list(root.glob("data/*/*.parquet"))) > 1
    (root / "README.md").write_text("kept")
    write_dataset(root, [make_synthetic_episode(7)], robot="panda", fps=20.0)
    assert [p.relative_to(root).as_posix() for p in sorted(root.glob("**/*.parquet"))] == [
        "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/tasks.parquet"]  # fmt: skip
    assert (root / "README.md").read_text() == "kept" and not (tmp_path / ".ds.writing").exists()
    assert [e.seed for e in load_dataset(root).episodes] == [7]


@pytest.mark.slow
def test_one_scene_is_demonstrated_under_several_instructions():
    from bicpo_wbc.episodes import make_expert_episode, make_scene_instruction_episode

    own, first, second = (make_scene_instruction_episode((5, v)) for v in (0, 1, 2))
    reference = make_expert_episode(5)
    assert own.instruction == reference.instruction and np.array_equal(own.action, reference.action)
    for variant in (first, second):  # the same start, another draw of the instruction
        np.testing.assert_array_equal(variant.objects[0], own.objects[0])
        np.testing.assert_array_equal(variant.state[0], own.state[0])
    assert len({own.instruction, first.instruction, second.instruction}) > 1
    assert all(e.success and e.seed == 5 for e in (own, first, second))
