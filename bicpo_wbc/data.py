"""Demonstrations: generate, store, load, normalize, and rebuild (request r, delay k) pairs.

On disk a dataset is a LeRobot dataset of format v3.0, the one `lerobot.datasets.LeRobotDataset`
reads (lerobot >= 0.4; `LeRobotDataset(repo_id, root=DIR)`), without videos:

    root/
      meta/info.json        codebase_version "v3.0", fps, robot_type, features (name -> dtype,
                            shape, names; the index columns included), counts, path templates
      meta/stats.json       per feature over every frame: min, max, mean, std, count, q01, q10,
                            q50, q90, q99 (lists; count [frames])
      meta/tasks.parquet    one row per instruction, row i for task_index i: the instruction is
                            the table's pandas index "task", the column is task_index
      meta/episodes/chunk-000/file-000.parquet
                            one row per episode, in episode order: episode_index, tasks [str],
                            length, data/chunk_index, data/file_index, dataset_from_index and
                            dataset_to_index (its global frame range [from, to)),
                            meta/episodes/chunk_index, meta/episodes/file_index, the episode's
                            statistics stats/<feature>/<min|max|mean|std|count|q01..q99>, and
                            this package's success (bool), seed, labelled_from (int64)
      data/chunk-000/file-000.parquet
                            one row per control cycle, many episodes per file (one row group
                            each, in episode order); a new file once a file's Arrow data would
                            reach data_files_size_in_mb, a new chunk folder every chunks_size files

Columns of the data files (one row per control cycle t, n command channels):
    observation.state              float32 (2n,)   measured [q; v] after the previous cycle
    observation.environment_state  float32 (N_obj * d_obj,) flattened object tokens (sim's
                                   layout; `Episode.objects`)
    action                         float64 (n,)    the joint command executed in cycle t
    action.task                    float64 (d_a,)  the task-space action of cycle t (zeros if none)
    servo.q, servo.v, servo.a, servo.command  float64 (n,)  the servo setpoint state at the start
                                   of cycle t (command = u_{t-1}), from which any rollout is exact
    timestamp float32 (s, frame_index / fps); frame_index, episode_index, index (the global
    frame), task_index int64. A feature of shape (1,) is a plain column, as LeRobot expects.

Exact only in this module's reader: the float64 columns (action, action.task, servo.*) and the
float64 statistics. `load_dataset` returns them bit for bit; LeRobot hands every numeric column
back as a float32 tensor (about 1e-7 relative off), so nothing in this package relies on float64
surviving another tool. The observation columns are float32 on disk and exact everywhere.

The layout this package wrote before (codebase_version "v2.1": one parquet file per episode,
meta/episodes.jsonl, meta/tasks.jsonl, features without the index columns) is not LeRobot's
any more; `load_dataset` still reads it, with a `LegacyDatasetWarning`, and
`python -m bicpo_wbc.data rewrite DIR` (`rewrite_dataset`) rewrites it as v3.0.

Any (r, k) training pair can be rebuilt from these: the state at r, the outgoing commands
action[r : r+k], and the target chunk action[r+k : r+k+H]. An episode's actions are the
expert's from cycle `labelled_from` on (0 for a demonstration; later for a correction episode,
where a policy drove first, `bicpo_wbc.corrections`): only chunks from there on are targets.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from bicpo_wbc.errors import BicpoError

if TYPE_CHECKING:
    from bicpo_wbc.episode_store import EpisodeStore

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 200
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

#: On-disk name and dtype of each `Episode` array field.
_VECTOR_COLUMNS = {
    "observation.state": ("state", np.float32),
    "observation.environment_state": ("objects", np.float32),
    "action": ("action", np.float64),
    "action.task": ("task_action", np.float64),
    "servo.q": ("servo_q", np.float64),
    "servo.v": ("servo_v", np.float64),
    "servo.a": ("servo_a", np.float64),
    "servo.command": ("servo_command", np.float64),
}
_INDEX_COLUMNS = {
    "timestamp": np.float32,
    "frame_index": np.int64,
    "episode_index": np.int64,
    "index": np.int64,
    "task_index": np.int64,
}
_LEGACY_VERSIONS = ("v2.0", "v2.1")
_LEGACY_EPISODE_PATH = "data/chunk-{chunk:03d}/episode_{episode:06d}.parquet"
_LEGACY_NAMES = {"observation.objects": "observation.environment_state"}
#: pandas' parquet metadata that makes "task" the index of meta/tasks.parquet for pandas readers
#: (LeRobot: `pd.read_parquet(...)`, then `tasks.iloc[task_index].name` is the instruction).
_TASKS_PANDAS_METADATA = {
    "index_columns": ["task"],
    "column_indexes": [
        {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
         "metadata": {"encoding": "UTF-8"}},
    ],
    "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
    ],
    "attributes": {},
    "creator": {"library": "pyarrow", "version": pa.__version__},
}  # fmt: skip


class DatasetError(BicpoError, ValueError):
    """A dataset folder that is missing, incomplete, or inconsistent; names the file."""


class LegacyDatasetWarning(UserWarning):
    """A dataset in the layout this package wrote before LeRobot's v3.0 (it still loads)."""


@dataclass(frozen=True)
class Episode:
    """One demonstration, T control cycles. Array fields are (T, dim) as in the module docstring.

    Attributes:
        instruction: the instruction text.
        state, objects, action, task_action, servo_q, servo_v, servo_a, servo_command: per cycle.
        success: whether the task predicate held at the end.
        seed: the seed that generated it.
        labelled_from: the first cycle whose action is the expert's (earlier ones were a
            policy's, kept as the history of the states it led to).
    """

    instruction: str
    state: np.ndarray
    objects: np.ndarray
    action: np.ndarray
    task_action: np.ndarray
    servo_q: np.ndarray
    servo_v: np.ndarray
    servo_a: np.ndarray
    servo_command: np.ndarray
    success: bool
    seed: int
    labelled_from: int = 0

    @property
    def length(self) -> int:
        return self.action.shape[0]

    def columns(self) -> dict[str, np.ndarray]:
        """The array fields by their column name on disk, each (T, dim)."""
        return {name: getattr(self, field) for name, (field, _) in _VECTOR_COLUMNS.items()}

    def validate(self) -> None:
        """Raise DatasetError unless every field is finite and has T rows, and labelled_from is a
        cycle of the episode."""
        if not 0 <= self.labelled_from < self.length:
            raise DatasetError(f"labelled_from = {self.labelled_from}, expected a cycle in [0, {self.length})")
        for name, value in self.columns().items():
            if value.ndim != 2 or value.shape[0] != self.length:
                raise DatasetError(f"episode column {name} has shape {value.shape}, expected ({self.length}, dim)")
            if not np.all(np.isfinite(value)):
                raise DatasetError(f"episode column {name} has non-finite values")


def _column_array(values: np.ndarray, dtype) -> pa.Array:
    """(T, w) values as a fixed-size list column, or as a plain column where w = 1."""
    values = np.ascontiguousarray(values, dtype=dtype)
    if values.shape[1] == 1:
        return pa.array(values[:, 0])
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _column_values(column: pa.ChunkedArray, width: int, dtype, where: Path) -> np.ndarray:
    """A column read back as (T, width) values of `dtype`."""
    column = column.combine_chunks()
    flat = column.flatten() if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) else column
    values = flat.to_numpy(zero_copy_only=False)
    if values.size != len(column) * width:
        raise DatasetError(f"{where}: a column holds {values.size} values for {len(column)} rows, expected width {width}")
    return values.astype(dtype).reshape(len(column), width)


def _statistics(values: np.ndarray) -> dict[str, list]:
    """LeRobot's statistics of (T, w) values over the T frames: min, max, mean, std (population),
    count [T], and the quantiles q01..q99 (exact, linear interpolation between order statistics
    as numpy's default); lists of w floats, JSON-ready."""
    ordered = np.sort(values.astype(np.float64), axis=0)
    t = ordered.shape[0]
    stats = {
        "min": ordered[0].tolist(),
        "max": ordered[-1].tolist(),
        "mean": ordered.mean(axis=0).tolist(),
        "std": ordered.std(axis=0).tolist(),
        "count": [int(t)],
    }
    for key, q in QUANTILES.items():
        position = q * (t - 1)
        low = int(np.floor(position))
        high = min(low + 1, t - 1)
        stats[key] = (ordered[low] + (ordered[high] - ordered[low]) * (position - low)).tolist()
    return stats


def _frame_columns(episodes: list[Episode], tasks: dict[str, int], fps: float) -> dict[str, np.ndarray]:
    """Every data column over all frames of `episodes`, each (total frames, w), in dtype."""
    lengths = [e.length for e in episodes]
    columns = {
        name: np.concatenate([e.columns()[name] for e in episodes]).astype(dtype, copy=False)
        for name, (_, dtype) in _VECTOR_COLUMNS.items()
    }
    frames = np.concatenate([np.arange(t, dtype=np.int64) for t in lengths])
    columns["timestamp"] = (frames / fps).astype(np.float32)[:, None]
    columns["frame_index"] = frames[:, None]
    columns["episode_index"] = np.repeat(np.arange(len(episodes), dtype=np.int64), lengths)[:, None]
    columns["index"] = np.arange(frames.size, dtype=np.int64)[:, None]
    columns["task_index"] = np.repeat(np.array([tasks[e.instruction] for e in episodes], dtype=np.int64), lengths)[:, None]
    return columns


def _dtype(name: str):
    return _VECTOR_COLUMNS[name][1] if name in _VECTOR_COLUMNS else _INDEX_COLUMNS[name]


def _file_indices(sizes: list[int], limit_bytes: float, chunks_size: int) -> list[tuple[int, int]]:
    """(chunk_index, file_index) of consecutive items of `sizes` bytes: an item opens the next
    file when its file already holds one and would reach `limit_bytes` with it; file indices
    run 0 .. chunks_size - 1 in a chunk."""
    chunk, file, held, where = 0, 0, 0, []
    for size in sizes:
        if held and held + size >= limit_bytes:
            chunk, file = (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)
            held = 0
        held += size
        where.append((chunk, file))
    return where


def _write_grouped(root: Path, template: str, tables: list[pa.Table], where: list[tuple[int, int]]) -> None:
    """Write `tables` into the files `where` names (consecutive runs), one row group per table."""
    writer, current = None, None
    for table, (chunk, file) in zip(tables, where):
        if (chunk, file) != current:
            if writer is not None:
                writer.close()
            path = root / template.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            writer, current = pq.ParquetWriter(path, table.schema), (chunk, file)
        writer.write_table(table)
    if writer is not None:
        writer.close()


def _fps_value(fps: float) -> int | float:
    """fps as LeRobot stores it: an int where it is whole."""
    if not fps > 0:
        raise DatasetError(f"fps = {fps}, expected > 0")
    return int(fps) if float(fps).is_integer() else float(fps)


def write_dataset(
    root: str | Path,
    episodes: list[Episode],
    *,
    robot: str,
    fps: float,
    names: dict[str, list[str]] | None = None,
    data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
    chunks_size: int = CHUNKS_SIZE,
) -> Path:
    """Write episodes (and their statistics) to `root` as a LeRobot v3.0 dataset.

    Args:
        root: the dataset folder. Its `meta/` and `data/` are replaced once the new ones are
            complete (written beside it first); anything else in it is left alone.
        episodes: in episode order; their instructions are the tasks, indexed in order of first
            appearance.
        robot: info.json's robot_type.
        fps: frames (control cycles) per second.
        names: optional per-dimension names of vector features, by column name (info.json's
            `names`; None otherwise).
        data_files_size_in_mb: the Arrow size (uncompressed, so the files stay under it) past
            which a data or episode-metadata file is closed and the next one opened.
        chunks_size: files per chunk folder.

    Returns:
        root, as a Path.
    """
    root = Path(root)
    if not episodes:
        raise DatasetError("no episodes to write")
    if not (data_files_size_in_mb > 0 and chunks_size > 0):
        raise DatasetError(f"data_files_size_in_mb = {data_files_size_in_mb}, chunks_size = {chunks_size}: expected > 0")
    fps = _fps_value(fps)
    widths = {name: value.shape[1] for name, value in episodes[0].columns().items()}
    names = dict(names or {})
    for name, labels in names.items():
        if name not in widths or len(labels) != widths[name]:
            raise DatasetError(f"names for {name!r}: {len(labels)} labels, expected a vector feature of {list(widths)} with as many as its width")
    tasks: dict[str, int] = {}
    for e, episode in enumerate(episodes):
        episode.validate()
        for name, value in episode.columns().items():
            if value.shape[1] != widths[name]:
                raise DatasetError(f"episode {e} column {name} has width {value.shape[1]}, expected {widths[name]}")
        tasks.setdefault(episode.instruction, len(tasks))

    columns = _frame_columns(episodes, tasks, fps)
    table = pa.table({name: _column_array(value, _dtype(name)) for name, value in columns.items()})
    row_bytes = sum(value.shape[1] * value.dtype.itemsize for value in columns.values())
    ends = np.cumsum([e.length for e in episodes])
    records = []
    for e, episode in enumerate(episodes):
        start, end = int(ends[e]) - episode.length, int(ends[e])
        record = {
            "episode_index": e,
            "tasks": [episode.instruction],
            "length": episode.length,
            "dataset_from_index": start,
            "dataset_to_index": end,
            "success": bool(episode.success),
            "seed": int(episode.seed),
            "labelled_from": int(episode.labelled_from),
        }
        for name, value in columns.items():
            for key, stat in _statistics(value[start:end]).items():
                record[f"stats/{name}/{key}"] = stat
        records.append(record)

    limit = data_files_size_in_mb * 1024**2
    data_where = _file_indices([e.length * row_bytes for e in episodes], limit, chunks_size)
    for record, (chunk, file) in zip(records, data_where):
        record["data/chunk_index"], record["data/file_index"] = chunk, file
    meta_table = pa.Table.from_pylist(records)
    row_size = meta_table.nbytes / len(records)
    meta_where = _file_indices([row_size] * len(records), limit, chunks_size)
    meta_table = meta_table.append_column("meta/episodes/chunk_index", pa.array([c for c, _ in meta_where], pa.int64()))
    meta_table = meta_table.append_column("meta/episodes/file_index", pa.array([f for _, f in meta_where], pa.int64()))

    features = {
        name: {"dtype": np.dtype(_dtype(name)).name, "shape": [widths.get(name, 1)], "names": names.get(name)}
        for name in table.column_names
    }
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot,
        "total_episodes": len(episodes),
        "total_frames": table.num_rows,
        "total_tasks": len(tasks),
        "chunks_size": chunks_size,
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "fps": fps,
        "splits": {"train": f"0:{len(episodes)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }
    stats = {name: _statistics(value) for name, value in columns.items()}
    task_table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()), "task": pa.array(list(tasks))})
    task_table = task_table.replace_schema_metadata({b"pandas": json.dumps(_TASKS_PANDAS_METADATA).encode()})

    staging = root.parent / f".{root.name}.writing"  # a crashed write's leftovers go too
    if staging.exists():
        shutil.rmtree(staging)
    episode_tables = [table.slice(r["dataset_from_index"], r["length"]) for r in records]
    _write_grouped(staging, DATA_PATH, episode_tables, data_where)
    for chunk, file in sorted(set(meta_where)):
        rows = [i for i, w in enumerate(meta_where) if w == (chunk, file)]
        _write_grouped(staging, EPISODES_PATH, [meta_table.take(rows)], [(chunk, file)])
    pq.write_table(task_table, staging / TASKS_PATH)
    (staging / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    (staging / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    root.mkdir(parents=True, exist_ok=True)
    for part in ("meta", "data"):  # meta first out, last in: info.json marks a complete dataset
        if (root / part).exists():
            shutil.rmtree(root / part)
    for part in ("data", "meta"):
        (staging / part).rename(root / part)
    staging.rmdir()
    return root


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset: its metadata and episodes (as `Episode`s with float64/32 arrays).

    Attributes:
        root: the folder.
        info: meta/info.json as read.
        episodes: the loaded episodes, in the order asked for (all: episode order).
        stats: meta/stats.json (feature -> statistic -> list), or None if not read.
        indices: the episode_index of each loaded episode.
    """

    root: Path
    info: dict
    episodes: tuple[Episode, ...]
    stats: dict | None
    indices: tuple[int, ...] = ()

    @property
    def robot(self) -> str:
        return self.info["robot_type"]

    def compute_stats(self) -> dict:
        """Statistics of each vector column over every loaded frame (as in meta/stats.json)."""
        return {
            name: _statistics(np.concatenate([e.columns()[name] for e in self.episodes]))
            for name in _VECTOR_COLUMNS
        }


def _read_json(path: Path):
    try:
        text = path.read_text()
    except FileNotFoundError as exc:
        raise DatasetError(f"{path}: missing") from exc
    try:
        if path.suffix == ".jsonl":
            return [json.loads(line) for line in text.splitlines() if line.strip()]
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc


def _read_parquet(path: Path, what: str, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except (FileNotFoundError, OSError, pa.ArrowInvalid, KeyError) as exc:
        raise DatasetError(f"{path}: cannot read {what} ({exc})") from exc


def _episode(instruction: str, columns: dict[str, np.ndarray], success, seed, labelled_from) -> Episode:
    fields = {field: columns[name] for name, (field, _) in _VECTOR_COLUMNS.items()}
    return Episode(instruction=instruction, success=bool(success), seed=int(seed), labelled_from=int(labelled_from),
                   **fields)  # fmt: skip


def _selection(episodes: Sequence[int] | None, total: int, where: Path) -> list[int]:
    if episodes is None:
        return list(range(total))
    chosen = [int(e) for e in episodes]
    outside = [e for e in chosen if not 0 <= e < total]
    if outside:
        raise DatasetError(f"{where}: episodes {outside} asked for, the dataset has episodes 0..{total - 1}")
    return chosen


def load_dataset(root: str | Path, *, with_stats: bool = True, episodes: Sequence[int] | None = None) -> Dataset:
    """Read a dataset written by `write_dataset` (or in the layout this package wrote before).

    Args:
        root: the dataset folder.
        with_stats: read meta/stats.json too.
        episodes: the episode indices to load, in this order (None: all); only their data files
            are read.

    Raises:
        DatasetError: a file is missing, unreadable or inconsistent with the metadata (the
            message names it), or the dataset is of another format version.
    """
    root = Path(root)
    info = _read_json(root / "meta" / "info.json")
    version = info.get("codebase_version")
    if version in _LEGACY_VERSIONS and (root / "meta" / "episodes.jsonl").is_file():
        warnings.warn(
            f"{root}: dataset in this package's earlier layout ({version}), which LeRobot no longer reads; "
            f"`python -m bicpo_wbc.data rewrite {root}` rewrites it as {CODEBASE_VERSION}",
            LegacyDatasetWarning,
            stacklevel=2,
        )
        loaded, indices = _load_legacy(root, info, episodes)
    elif version == CODEBASE_VERSION:
        loaded, indices = _load_v3(root, info, episodes)
    else:
        raise DatasetError(
            f"{root / 'meta' / 'info.json'}: codebase_version {version!r}, expected {CODEBASE_VERSION!r} "
            f"(or this package's earlier {_LEGACY_VERSIONS[-1]!r} layout, which `rewrite_dataset` converts)"
        )
    stats = _read_json(root / "meta" / "stats.json") if with_stats else None
    return Dataset(root=root, info=info, episodes=tuple(loaded), stats=stats, indices=tuple(indices))


def _load_v3(root: Path, info: dict, episodes: Sequence[int] | None) -> tuple[list[Episode], list[int]]:
    features = info.get("features", {})
    missing = [name for name in (*_VECTOR_COLUMNS, *_INDEX_COLUMNS) if name not in features]
    if missing:
        raise DatasetError(f"{root / 'meta' / 'info.json'}: features {missing} are not declared")
    widths = {name: int(np.prod(features[name]["shape"])) for name in (*_VECTOR_COLUMNS, *_INDEX_COLUMNS)}

    meta_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not meta_files:
        raise DatasetError(f"{root / 'meta' / 'episodes'}: no episode metadata files")
    wanted = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
              "dataset_to_index", "success", "seed", "labelled_from"]  # fmt: skip
    parts = []
    for path in meta_files:
        try:
            names = set(pq.read_schema(path).names)
        except (OSError, pa.ArrowInvalid) as exc:
            raise DatasetError(f"{path}: cannot read episode metadata ({exc})") from exc
        absent = [c for c in wanted if c not in names and c != "labelled_from"]
        if absent:
            raise DatasetError(f"{path}: episode metadata lacks columns {absent}")
        parts.append(_read_parquet(path, "episode metadata", columns=[c for c in wanted if c in names]).to_pylist())
    records = [r for part in parts for r in part]
    order = [r["episode_index"] for r in records]
    if order != list(range(len(records))) or len(records) != info.get("total_episodes"):
        raise DatasetError(
            f"{root / 'meta' / 'episodes'}: episode rows {order[:10]}... for total_episodes = "
            f"{info.get('total_episodes')}, expected 0, 1, ... in order"
        )
    task_table = _read_parquet(root / TASKS_PATH, "tasks", columns=["task", "task_index"])
    tasks = task_table.column("task").to_pylist()
    if task_table.column("task_index").to_pylist() != list(range(len(tasks))):
        raise DatasetError(f"{root / TASKS_PATH}: row i must hold task_index i")

    chosen = _selection(episodes, len(records), root)
    by_file: dict[tuple[int, int], list[int]] = {}
    for e in dict.fromkeys(chosen):
        by_file.setdefault((records[e]["data/chunk_index"], records[e]["data/file_index"]), []).append(e)
    loaded: dict[int, Episode] = {}
    for (chunk, file), members in by_file.items():
        path = root / info.get("data_path", DATA_PATH).format(chunk_index=chunk, file_index=file)
        table = _read_parquet(path, f"episodes {members}")
        absent = [c for c in widths if c not in table.column_names]
        if absent:
            raise DatasetError(f"{path}: missing columns {absent}")
        arrays = {name: _column_values(table.column(name), widths[name], _dtype(name), path) for name in widths}
        episode_column = arrays["episode_index"][:, 0]
        by_episode = np.argsort(episode_column, kind="stable")
        bounds = np.searchsorted(episode_column[by_episode], [members, np.add(members, 1)])
        for e, low, high in zip(members, *bounds):
            record, rows = records[e], by_episode[low:high]
            index, frames = arrays["index"][rows, 0], arrays["frame_index"][rows, 0]
            span = np.arange(record["dataset_from_index"], record["dataset_to_index"])
            if rows.size != record["length"] or not np.array_equal(index, span) or not np.array_equal(
                frames, np.arange(rows.size)
            ):
                raise DatasetError(
                    f"{path}: episode {e} has {rows.size} frames (index {index[:1]}..), expected "
                    f"{record['length']} with index {record['dataset_from_index']}..{record['dataset_to_index'] - 1}"
                )
            task = int(arrays["task_index"][rows[0], 0]) if rows.size else -1
            if not 0 <= task < len(tasks) or tasks[task] != record["tasks"][0]:
                raise DatasetError(f"{path}: episode {e} has task_index {task}, not that of {record['tasks'][0]!r}")
            columns = {name: arrays[name][rows] for name in _VECTOR_COLUMNS}
            loaded[e] = _episode(record["tasks"][0], columns, record["success"], record["seed"],
                                 record.get("labelled_from", 0))  # fmt: skip
    return [loaded[e] for e in chosen], chosen


def _load_legacy(root: Path, info: dict, episodes: Sequence[int] | None) -> tuple[list[Episode], list[int]]:
    """This package's earlier layout: one file per episode, meta/episodes.jsonl."""
    records = _read_json(root / "meta" / "episodes.jsonl")
    chosen = _selection(episodes, len(records), root)
    loaded = []
    for position in chosen:
        record = records[position]
        e = record["episode_index"]
        path = root / _LEGACY_EPISODE_PATH.format(chunk=e // info.get("chunks_size", CHUNKS_SIZE), episode=e)
        table = _read_parquet(path, f"episode {e}")
        table = table.rename_columns([_LEGACY_NAMES.get(c, c) for c in table.column_names])
        missing = [c for c in _VECTOR_COLUMNS if c not in table.column_names]
        if missing:
            raise DatasetError(f"{path}: missing columns {missing}")
        columns = {}
        for name, (_, dtype) in _VECTOR_COLUMNS.items():
            column = table.column(name)
            columns[name] = _column_values(column, column.type.list_size, dtype, path)
        loaded.append(_episode(record["tasks"][0], columns, record["success"], record["seed"],
                               record.get("labelled_from", 0)))  # fmt: skip
    return loaded, chosen


def rewrite_dataset(root: str | Path, out: str | Path | None = None) -> Path:
    """Rewrite a dataset (this package's earlier layout, or v3.0) as v3.0 into `out` (default:
    in place; every episode is read before anything is replaced). Returns the folder written."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LegacyDatasetWarning)
        dataset = load_dataset(root, with_stats=False)
    return write_dataset(out if out is not None else root, list(dataset.episodes), robot=dataset.robot,
                         fps=dataset.info["fps"])  # fmt: skip


@dataclass(frozen=True)
class RequestPair:
    """One (request r, delay k) training pair rebuilt from an episode.

    Attributes:
        episode, request, delay: indices e, r and k.
        servo: (4, n) the servo setpoint state [q; v; a; command] at r.
        outgoing: (k, n) action[r : r+k].
        target: (H, n) action[r+k : r+k+H], the last action held past the episode's end.
        target_task: (H, d_a) the same cycles of action.task.
        history: (T_h, n) the executed commands before r (left-padded with the first servo q).
    """

    episode: int
    request: int
    delay: int
    servo: np.ndarray
    outgoing: np.ndarray
    target: np.ndarray
    target_task: np.ndarray
    history: np.ndarray


def _held(values: np.ndarray, start: int, length: int) -> np.ndarray:
    """values[start : start+length], holding the last row past the end."""
    index = np.minimum(np.arange(start, start + length), values.shape[0] - 1)
    return values[index]


def request_pairs(dataset: Dataset, *, horizon: int, delays: tuple[int, ...], history: int, stride: int = 1):
    """Every (r, k) pair with r on a `stride` grid, k in `delays`, r + k inside the episode."""
    for e, episode in enumerate(dataset.episodes):
        for k in delays:
            for r in range(0, episode.length - k, stride):
                servo = np.stack([episode.servo_q[r], episode.servo_v[r], episode.servo_a[r], episode.servo_command[r]])
                past = episode.action[max(0, r - history) : r]
                pad = np.repeat(episode.servo_q[:1], history - past.shape[0], axis=0)
                yield RequestPair(
                    episode=e,
                    request=r,
                    delay=k,
                    servo=servo,
                    outgoing=episode.action[r : r + k],
                    target=_held(episode.action, r + k, horizon),
                    target_task=_held(episode.task_action, r + k, horizon),
                    history=np.concatenate([pad, past]),
                )


def generate_episodes(
    make_episode: Callable[[Any], Episode],
    seeds: list,
    *,
    workers: int | None = None,
    progress: bool = True,
    store: EpisodeStore | None = None,
) -> list[Episode]:
    """Run `make_episode(seed)` for every seed (an int, or e.g. a (scene, variant) tuple), in
    parallel processes, with a progress bar.

    `make_episode` must be a module-level function (it is sent to worker processes). The result
    is in seed order whatever the workers' timing, so a dataset is reproducible from its seeds.
    `store` (seeds must then be store jobs, `bicpo_wbc.episode_store.StoredJob`): each result is
    kept there as it arrives, and a seed already kept is loaded instead of run, so an
    interrupted recording resumes with the same results.
    """
    kept = {} if store is None else {i: store.load(seed) for i, seed in enumerate(seeds) if store.has(seed)}
    missing = [i for i in range(len(seeds)) if i not in kept]
    workers = workers or min(max(len(missing), 1), os.cpu_count() or 1)
    bar = functools.partial(tqdm, total=len(seeds), initial=len(kept), disable=not progress, desc="episodes")
    if workers <= 1 or len(missing) <= 1:
        _collect(bar(make_episode(seeds[i]) for i in missing), missing, seeds, kept, store)
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            _collect(bar(pool.map(make_episode, [seeds[i] for i in missing])), missing, seeds, kept, store)
    return [kept[i] for i in range(len(seeds))]


def _collect(finished, missing: list[int], seeds: list, kept: dict, store: EpisodeStore | None) -> None:
    """Put the episodes of `finished` (those of `missing`, in order) into `kept` by seed index,
    keeping each in `store` as it arrives."""
    for i, episode in zip(missing, finished):
        kept[i] = episode
        if store is not None:
            store.save(seeds[i], episode)


def main(argv: list[str] | None = None) -> None:
    """`python -m bicpo_wbc.data rewrite DIR [--out OUT]`: rewrite a dataset as LeRobot v3.0."""
    parser = argparse.ArgumentParser(prog="python -m bicpo_wbc.data", description=main.__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    rewrite = commands.add_parser("rewrite", help="rewrite a dataset (earlier layout or v3.0) as LeRobot v3.0")
    rewrite.add_argument("root", type=Path)
    rewrite.add_argument("--out", type=Path, default=None, help="where to write (default: in place)")
    args = parser.parse_args(argv)
    written = rewrite_dataset(args.root, args.out)
    info = _read_json(written / "meta" / "info.json")
    print(f"{written}: {info['total_episodes']} episodes, {info['total_frames']} frames, {CODEBASE_VERSION}")


if __name__ == "__main__":
    main()
