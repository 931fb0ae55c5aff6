"""Demonstrations: generate, store, load, normalize, and rebuild (request r, delay k) pairs.

On disk a dataset follows LeRobot's parquet layout (v2), so other tools read it:

    root/
      meta/info.json          fps, robot, features (name -> dtype, shape), counts
      meta/tasks.jsonl        {"task_index": i, "task": "<instruction>"}
      meta/episodes.jsonl     {"episode_index": e, "tasks": [...], "length": T, "success": b, "seed": s,
                               "labelled_from": c}
      meta/stats.json         per-feature mean, std, min, max (normalization statistics)
      data/chunk-000/episode_000000.parquet   one row per control cycle

Columns of an episode file (one row per control cycle t, n command channels):
    observation.state   float32 (2n,)  measured [q; v] after the previous cycle
    observation.objects float32 (N_obj * d_obj,) flattened object tokens (sim's layout)
    action              float64 (n,)   the joint command executed in cycle t
    action.task         float64 (d_a,) the task-space action of cycle t (NaN-free; zeros if none)
    servo.q, servo.v, servo.a, servo.command  float64 (n,)  the servo setpoint state at the
                        start of cycle t (command = u_{t-1}), from which any rollout is exact
    timestamp float32 (s), frame_index, episode_index, index, task_index int64

Any (r, k) training pair can be rebuilt from these: the state at r, the outgoing commands
action[r : r+k], and the target chunk action[r+k : r+k+H]. An episode's actions are the
expert's from cycle `labelled_from` on (0 for a demonstration; later for a correction episode,
where a policy drove first, `bicpo_wbc.corrections`): only chunks from there on are targets.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

CODEBASE_VERSION = "v2.1"
_EPISODE_PATH = "data/chunk-{chunk:03d}/episode_{episode:06d}.parquet"
_CHUNK_SIZE = 1000
_VECTOR_COLUMNS = {
    "observation.state": np.float32,
    "observation.objects": np.float32,
    "action": np.float64,
    "action.task": np.float64,
    "servo.q": np.float64,
    "servo.v": np.float64,
    "servo.a": np.float64,
    "servo.command": np.float64,
}


class DatasetError(ValueError):
    """A dataset folder that is missing, incomplete, or inconsistent; names the file."""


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
        return {
            "observation.state": self.state,
            "observation.objects": self.objects,
            "action": self.action,
            "action.task": self.task_action,
            "servo.q": self.servo_q,
            "servo.v": self.servo_v,
            "servo.a": self.servo_a,
            "servo.command": self.servo_command,
        }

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


def _vector_array(values: np.ndarray, dtype) -> pa.Array:
    values = np.ascontiguousarray(values, dtype=dtype)
    flat = pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def write_dataset(root: str | Path, episodes: list[Episode], *, robot: str, fps: float) -> Path:
    """Write episodes (and their normalization statistics) to `root` in the layout above."""
    root = Path(root)
    if not episodes:
        raise DatasetError("no episodes to write")
    (root / "meta").mkdir(parents=True, exist_ok=True)
    tasks = sorted({e.instruction for e in episodes})
    task_index = {t: i for i, t in enumerate(tasks)}
    widths = {name: value.shape[1] for name, value in episodes[0].columns().items()}
    index = 0
    with open(root / "meta" / "episodes.jsonl", "w") as episodes_file:
        for e, episode in enumerate(episodes):
            episode.validate()
            columns = episode.columns()
            for name, value in columns.items():
                if value.shape[1] != widths[name]:
                    raise DatasetError(f"episode {e} column {name} has width {value.shape[1]}, expected {widths[name]}")
            t = episode.length
            table = {name: _vector_array(value, _VECTOR_COLUMNS[name]) for name, value in columns.items()}
            table["timestamp"] = pa.array((np.arange(t) / fps).astype(np.float32))
            table["frame_index"] = pa.array(np.arange(t, dtype=np.int64))
            table["episode_index"] = pa.array(np.full(t, e, dtype=np.int64))
            table["index"] = pa.array(np.arange(index, index + t, dtype=np.int64))
            table["task_index"] = pa.array(np.full(t, task_index[episode.instruction], dtype=np.int64))
            path = root / _EPISODE_PATH.format(chunk=e // _CHUNK_SIZE, episode=e)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(table), path)
            index += t
            record = {
                "episode_index": e,
                "tasks": [episode.instruction],
                "length": t,
                "success": bool(episode.success),
                "seed": int(episode.seed),
                "labelled_from": int(episode.labelled_from),
            }
            episodes_file.write(json.dumps(record) + "\n")
    with open(root / "meta" / "tasks.jsonl", "w") as tasks_file:
        for task, i in task_index.items():
            tasks_file.write(json.dumps({"task_index": i, "task": task}) + "\n")
    features = {name: {"dtype": np.dtype(_VECTOR_COLUMNS[name]).name, "shape": [w]} for name, w in widths.items()}
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot,
        "fps": fps,
        "total_episodes": len(episodes),
        "total_frames": index,
        "total_tasks": len(tasks),
        "chunks_size": _CHUNK_SIZE,
        "data_path": _EPISODE_PATH.replace("{chunk:03d}", "{episode_chunk:03d}").replace(
            "{episode:06d}", "{episode_index:06d}"
        ),
        "features": features,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    dataset = load_dataset(root, with_stats=False)
    (root / "meta" / "stats.json").write_text(json.dumps(dataset.compute_stats(), indent=2))
    return root


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset: its metadata and episodes (as `Episode`s with float64/32 arrays)."""

    root: Path
    info: dict
    episodes: tuple[Episode, ...]
    stats: dict | None

    @property
    def robot(self) -> str:
        return self.info["robot_type"]

    def compute_stats(self) -> dict:
        """Per-feature mean, std, min, max over every frame (lists, JSON-ready)."""
        stats = {}
        for name in _VECTOR_COLUMNS:
            values = np.concatenate([e.columns()[name] for e in self.episodes]).astype(np.float64)
            stats[name] = {
                "mean": values.mean(axis=0).tolist(),
                "std": values.std(axis=0).tolist(),
                "min": values.min(axis=0).tolist(),
                "max": values.max(axis=0).tolist(),
            }
        return stats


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


def load_dataset(root: str | Path, *, with_stats: bool = True) -> Dataset:
    """Read a dataset written by `write_dataset` (or any dataset with the same columns)."""
    root = Path(root)
    info = _read_json(root / "meta" / "info.json")
    records = _read_json(root / "meta" / "episodes.jsonl")
    episodes = []
    for record in records:
        e = record["episode_index"]
        path = root / _EPISODE_PATH.format(chunk=e // info.get("chunks_size", _CHUNK_SIZE), episode=e)
        try:
            table = pq.read_table(path)
        except (FileNotFoundError, pa.ArrowInvalid) as exc:
            raise DatasetError(f"{path}: cannot read episode {e} ({exc})") from exc
        missing = [c for c in _VECTOR_COLUMNS if c not in table.column_names]
        if missing:
            raise DatasetError(f"{path}: missing columns {missing}")
        columns = {}
        for name, dtype in _VECTOR_COLUMNS.items():
            column = table.column(name).combine_chunks()
            width = column.type.list_size
            columns[name] = column.flatten().to_numpy().astype(dtype).reshape(-1, width)
        episodes.append(
            Episode(
                instruction=record["tasks"][0],
                state=columns["observation.state"],
                objects=columns["observation.objects"],
                action=columns["action"],
                task_action=columns["action.task"],
                servo_q=columns["servo.q"],
                servo_v=columns["servo.v"],
                servo_a=columns["servo.a"],
                servo_command=columns["servo.command"],
                success=bool(record["success"]),
                seed=int(record["seed"]),
                labelled_from=int(record.get("labelled_from", 0)),
            )
        )
    stats = _read_json(root / "meta" / "stats.json") if with_stats else None
    return Dataset(root=root, info=info, episodes=tuple(episodes), stats=stats)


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
) -> list[Episode]:
    """Run `make_episode(seed)` for every seed (an int, or e.g. a (scene, variant) tuple), in
    parallel processes, with a progress bar.

    `make_episode` must be a module-level function (it is sent to worker processes). The result
    is in seed order whatever the workers' timing, so a dataset is reproducible from its seeds.
    """
    workers = workers or min(len(seeds), os.cpu_count() or 1)
    if workers <= 1:
        return [make_episode(seed) for seed in tqdm(seeds, disable=not progress, desc="episodes")]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(tqdm(pool.map(make_episode, seeds), total=len(seeds), disable=not progress, desc="episodes"))
