"""The written dataset against LeRobot's dataset format v3.0.

LeRobot (>= 0.4, Python >= 3.12) cannot be installed beside this package, so the layout is
encoded here from its documentation (docs/source/lerobot-dataset-v3.mdx) and its reader
(src/lerobot/datasets: utils.py path templates and DatasetInfo fields, io_utils.py
load_nested_dataset / load_episodes / load_tasks, feature_utils.get_hf_features_from_features,
dataset_reader.py get_item, compute_stats.py statistics, utils/constants.py DEFAULT_FEATURES),
and read with the libraries LeRobot reads it with: HF `datasets` (data and episode files, cast
to the declared features) and pandas (meta/tasks.parquet).
"""

import json
import re

import datasets
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pa_ds
import pyarrow.parquet as pq
import pytest
import torch

from bicpo_wbc.data import load_dataset, request_pairs, write_dataset
from test_data import make_synthetic_episode

#: info.json of a dataset without videos: DatasetInfo's fields (no v2.1 total_chunks, total_videos).
INFO_KEYS = {
    "codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "robot_type", "splits",
}  # fmt: skip
#: DEFAULT_FEATURES: the index columns every LeRobot dataset declares.
INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
#: Columns of meta/episodes/*/*.parquet that the reader uses, with their Arrow types.
EPISODE_COLUMNS = {
    "episode_index": pa.int64(), "tasks": pa.list_(pa.string()), "length": pa.int64(),
    "data/chunk_index": pa.int64(), "data/file_index": pa.int64(),
    "dataset_from_index": pa.int64(), "dataset_to_index": pa.int64(),
    "meta/episodes/chunk_index": pa.int64(), "meta/episodes/file_index": pa.int64(),
}  # fmt: skip
STATISTICS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
FILE_NAME = re.compile(r"chunk-(\d{3})/file-(\d{3})\.parquet$")


def hf_features(features: dict) -> datasets.Features:
    """The `datasets` schema LeRobot casts the data files to: shape (1,) a scalar Value,
    shape (w,) a fixed-length Sequence."""
    return datasets.Features({
        name: datasets.Value(ft["dtype"]) if ft["shape"] == [1]
        else datasets.Sequence(length=ft["shape"][0], feature=datasets.Value(ft["dtype"]))
        for name, ft in features.items()
    })  # fmt: skip


def read_like_lerobot(root, cache, episodes=None):
    """(frames, episode rows, tasks) as LeRobotDatasetMetadata and DatasetReader load them."""
    info = json.loads((root / "meta" / "info.json").read_text())
    paths = [str(p) for p in sorted((root / "data").glob("*/*.parquet"))]
    filters = pa_ds.field("episode_index").isin(episodes) if episodes is not None else None
    frames = datasets.Dataset.from_parquet(paths, features=hf_features(info["features"]), filters=filters,
                                           cache_dir=str(cache))  # fmt: skip
    meta = datasets.Dataset.from_parquet([str(p) for p in sorted((root / "meta" / "episodes").glob("*/*.parquet"))],
                                         cache_dir=str(cache))  # fmt: skip
    meta = meta.select_columns([k for k in meta.features if not k.startswith("stats/")])
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    return frames, meta, tasks


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """Seven episodes (two instructions, lengths 12), about three per data file."""
    episodes = [make_synthetic_episode(s) for s in range(7)]
    probe = write_dataset(tmp_path_factory.mktemp("probe") / "ds", episodes[:1], robot="panda", fps=20.0)
    episode_bytes = pq.read_table(next(probe.glob("data/*/*.parquet"))).nbytes
    root = tmp_path_factory.mktemp("lerobot") / "ds"
    write_dataset(root, episodes, robot="panda", fps=20.0, data_files_size_in_mb=3.5 * episode_bytes / 1024**2)
    return root, episodes


def test_info_json_has_the_v3_keys_and_declares_every_column(written):
    root, episodes = written
    info = json.loads((root / "meta" / "info.json").read_text())
    assert set(info) == INFO_KEYS
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "panda"
    assert info["fps"] == 20 and isinstance(info["fps"], int)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["splits"] == {"train": "0:7"}
    assert info["total_episodes"] == 7 and info["total_frames"] == 84 and info["total_tasks"] == 2
    assert info["chunks_size"] > 0 and info["data_files_size_in_mb"] > 0 and info["video_files_size_in_mb"] > 0
    for name, feature in INDEX_FEATURES.items():
        assert info["features"][name] == feature
    for path in sorted(root.glob("data/*/*.parquet")):
        schema = pq.read_schema(path)
        assert set(schema.names) == set(info["features"])  # an undeclared column fails LeRobot's cast
        for name, feature in info["features"].items():
            assert set(feature) == {"dtype", "shape", "names"}
            arrow = schema.field(name).type
            if feature["shape"] == [1]:
                assert arrow == pa.from_numpy_dtype(np.dtype(feature["dtype"]))
            else:
                assert pa.types.is_fixed_size_list(arrow) and arrow.list_size == feature["shape"][0]
                assert arrow.value_type == pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    widths = {name: value.shape[1] for name, value in episodes[0].columns().items()}
    assert {name: info["features"][name]["shape"] for name in widths} == {n: [w] for n, w in widths.items()}


def test_tasks_parquet_is_indexed_by_the_task_string(written):
    root, episodes = written
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert tasks["task_index"].tolist() == list(range(len(tasks)))
    assert list(tasks.index) == list(dict.fromkeys(e.instruction for e in episodes))
    frames = pa.concat_tables(pq.read_table(p) for p in sorted(root.glob("data/*/*.parquet")))
    for e, episode in enumerate(episodes):  # dataset_reader.get_item: tasks.iloc[task_index].name
        task_index = frames.filter(pa.compute.equal(frames["episode_index"], e))["task_index"].to_pylist()
        assert {tasks.iloc[i].name for i in task_index} == {episode.instruction}


def test_episode_rows_cover_every_frame_once_and_point_at_their_files(written):
    root, episodes = written
    meta_paths = sorted(root.glob("meta/episodes/*/*.parquet"))
    meta = pa.concat_tables(pq.read_table(p) for p in meta_paths)
    for name, arrow in EPISODE_COLUMNS.items():
        assert meta.schema.field(name).type == arrow
    assert meta["episode_index"].to_pylist() == list(range(len(episodes)))  # row i is episode i
    assert meta["tasks"].to_pylist() == [[e.instruction] for e in episodes]
    assert meta["length"].to_pylist() == [e.length for e in episodes]
    starts, ends = meta["dataset_from_index"].to_numpy(), meta["dataset_to_index"].to_numpy()
    assert starts[0] == 0 and np.array_equal(starts[1:], ends[:-1]) and ends[-1] == sum(e.length for e in episodes)
    assert np.array_equal(ends - starts, meta["length"].to_numpy())
    for path in meta_paths:  # each row names the file it is in
        chunk, file = map(int, FILE_NAME.search(path.as_posix()).groups())
        table = pq.read_table(path)
        assert set(table["meta/episodes/chunk_index"].to_pylist()) == {chunk}
        assert set(table["meta/episodes/file_index"].to_pylist()) == {file}
    seen = []
    for row in meta.to_pylist():
        path = root / f"data/chunk-{row['data/chunk_index']:03d}/file-{row['data/file_index']:03d}.parquet"
        frames = pq.read_table(path)
        mine = frames.filter(pa.compute.equal(frames["episode_index"], row["episode_index"]))
        assert mine["index"].to_pylist() == list(range(row["dataset_from_index"], row["dataset_to_index"]))
        assert mine["frame_index"].to_pylist() == list(range(row["length"]))
        np.testing.assert_allclose(mine["timestamp"].to_numpy(), np.arange(row["length"]) / 20.0, rtol=1e-6)
        seen += mine["index"].to_pylist()
    assert sorted(seen) == list(range(84))


def test_data_files_hold_several_episodes_and_chunks_roll_over(written, tmp_path):
    root, episodes = written
    paths = sorted(root.glob("data/*/*.parquet"))
    per_file = [len(set(pq.read_table(p)["episode_index"].to_pylist())) for p in paths]
    assert len(paths) > 1 and max(per_file) > 1 and sum(per_file) == len(episodes)
    for path in paths:  # one row group per episode, in episode order
        parquet = pq.ParquetFile(path)
        groups = [parquet.read_row_group(i)["episode_index"].to_pylist() for i in range(parquet.num_row_groups)]
        assert all(len(set(g)) == 1 for g in groups) and [g[0] for g in groups] == sorted(g[0] for g in groups)
    everything = write_dataset(tmp_path / "one", episodes, robot="panda", fps=20.0)  # the 100 MB default
    assert [p.relative_to(everything).as_posix() for p in everything.glob("data/*/*.parquet")] == [
        "data/chunk-000/file-000.parquet"]  # fmt: skip
    small = write_dataset(tmp_path / "chunks", episodes[:5], robot="panda", fps=20.0, data_files_size_in_mb=1e-6,
                          chunks_size=2)  # fmt: skip
    assert [p.relative_to(small / "data").as_posix() for p in sorted(small.glob("data/*/*.parquet"))] == [
        "chunk-000/file-000.parquet", "chunk-000/file-001.parquet", "chunk-001/file-000.parquet",
        "chunk-001/file-001.parquet", "chunk-002/file-000.parquet"]  # fmt: skip
    assert [e.seed for e in load_dataset(small).episodes] == [0, 1, 2, 3, 4]


def test_statistics_have_lerobots_keys_per_episode_and_overall(written):
    root, episodes = written
    info = json.loads((root / "meta" / "info.json").read_text())
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert set(stats) == set(info["features"])
    meta = pa.concat_tables(pq.read_table(p) for p in sorted(root.glob("meta/episodes/*/*.parquet")))
    for name, feature in info["features"].items():
        assert set(stats[name]) == STATISTICS
        assert stats[name]["count"] == [84]
        for key in STATISTICS - {"count"}:
            assert len(stats[name][key]) == feature["shape"][0]
            assert meta.schema.field(f"stats/{name}/{key}").type == pa.list_(pa.float64())
        assert meta[f"stats/{name}/count"].to_pylist() == [[e.length] for e in episodes]
    actions = np.concatenate([e.action for e in episodes])
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(actions, 0.99, axis=0))
    means = np.array(meta["stats/action/mean"].to_pylist())  # aggregate_stats: count-weighted
    np.testing.assert_allclose(means.mean(axis=0), stats["action"]["mean"])
    np.testing.assert_allclose(np.array(meta["stats/action/min"].to_pylist()).min(axis=0), stats["action"]["min"])


def test_lerobots_reader_stack_loads_it_frame_for_frame(written, tmp_path):
    root, episodes = written
    frames, meta, tasks = read_like_lerobot(root, tmp_path / "cache")
    assert len(frames) == 84 and len(meta) == 7
    assert {"success", "seed", "labelled_from"} <= set(meta.column_names)  # kept as episode columns
    ours = load_dataset(root)
    for e, episode in enumerate(ours.episodes):
        row = meta[e]
        assert row["success"] == episodes[e].success and row["seed"] == episodes[e].seed
        rows = frames[row["dataset_from_index"] : row["dataset_to_index"]]
        assert rows["episode_index"] == [e] * episode.length
        assert {tasks.iloc[i].name for i in rows["task_index"]} == {episode.instruction}
        for name, value in episodes[e].columns().items():
            np.testing.assert_array_equal(np.array(rows[name], dtype=value.dtype), value)  # exact on disk
            np.testing.assert_array_equal(episode.columns()[name], value)  # and in this package's reader
    # LeRobot turns every numeric column into a torch tensor of the default dtype
    action = torch.tensor(frames[5]["action"])
    assert action.dtype == torch.float32
    np.testing.assert_allclose(action.numpy(), episodes[0].action[5], rtol=1e-6)


def test_an_episode_subset_and_action_chunks_as_lerobot_builds_them(written, tmp_path):
    root, episodes = written
    frames, meta, _ = read_like_lerobot(root, tmp_path / "cache", episodes=[4, 1])
    assert sorted(set(frames["episode_index"])) == [1, 4] and len(frames) == 24
    relative = {index: i for i, index in enumerate(frames["index"])}  # DatasetReader's index mapping
    delay, horizon = 3, 4
    ours = {(p.episode, p.request): p for p in request_pairs(load_dataset(root), horizon=horizon, delays=(delay,),
                                                             history=2)}  # fmt: skip
    for e in (1, 4):
        start, end = meta[e]["dataset_from_index"], meta[e]["dataset_to_index"]
        for r in (0, 5, 8):  # delta_timestamps {"action": [(k + i) / fps]}: indices clamped to the episode
            query = [max(start, min(end - 1, start + r + delay + i)) for i in range(horizon)]
            chunk = np.array(frames[[relative[q] for q in query]]["action"])
            np.testing.assert_array_equal(chunk, ours[(e, r)].target)
