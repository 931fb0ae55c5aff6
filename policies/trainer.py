"""A trainer shared by every ChunkPolicy, and safetensors checkpoints.

A checkpoint is a directory:
    model.safetensors   the policy's state_dict
    config.json         {"format", "policy_class", "config_class", "config": the config dataclass}
and, for checkpoints written while training,
    optimizer.safetensors   the optimizer's state tensors, keys "<param index>.<name>"
    trainer.json            step, trainer config, the optimizer's param groups and scalar state.
Nothing is pickled and nothing is unpickled.

The policy's class must take its config as the `config` argument of `__init__`, annotated with the
config's frozen dataclass (as `BicpoVLA(config: BicpoConfig)` does): that is how `load_checkpoint`
rebuilds the policy. Missing config fields take their defaults; unknown ones are an error.

Randomness: every update step s draws its batch and its loss noise from generators seeded from
(seed, rank, s), so a run resumed from a checkpoint continues exactly as the uninterrupted run.

Scale-out: with WORLD_SIZE > 1 (as set by `torchrun --nproc_per_node N`) the trainer joins the
process group (gloo on CPU, nccl on CUDA), wraps the policy in DistributedDataParallel, and each
rank draws its own `batch_size` samples; rank 0 logs, validates and writes checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Union

import numpy as np
import safetensors.torch
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from policies.base import ChunkPolicy, PolicyBatch
from policies.errors import PolicyError

CHECKPOINT_FORMAT = "bicpo-wbc-checkpoint-1"

# A callable (generator, batch_size) -> PolicyBatch, or a re-iterable of batches (a list, a
# DataLoader); under DDP rank i takes the items i, i + N, i + 2N, ... of an iterable.
Batches = Union[Callable[[torch.Generator, int], PolicyBatch], Iterable[PolicyBatch]]


class CheckpointError(PolicyError, ValueError):
    """A checkpoint file that is missing, corrupt, or does not match the policy; names the file."""


class TrainerError(PolicyError, RuntimeError):
    """A training run that cannot go on: non-finite loss, exhausted data, a bad config."""


@dataclass(frozen=True)
class TrainerConfig:
    """Training settings.

    Attributes:
        steps: total optimizer updates (a resumed run continues up to this count).
        lr: peak learning rate (AdamW).
        weight_decay: AdamW decay on weight matrices (tensors with ndim >= 2) only.
        batch_size: samples per process and step, passed to a callable `train_batches`.
        log_every, val_every, checkpoint_every: periods in steps (also at the last step).
        seed: the run's seed (batches and loss noise per step and rank derive from it).
        out_dir: where checkpoints `step_XXXXXXX/` and `log.jsonl` go; None writes nothing.
        grad_clip: max global gradient norm, or None.
        warmup_steps: linear warm-up from 0 to lr.
        schedule: "cosine" decays lr to 0 at `steps`; "constant" keeps it.
        device: torch device of the policy and batches.
        progress: show a tqdm bar (rank 0).
    """

    steps: int = 1000
    lr: float = 3e-4
    weight_decay: float = 1e-2
    batch_size: int = 64
    log_every: int = 50
    val_every: int = 500
    checkpoint_every: int = 1000
    seed: int = 0
    out_dir: str | None = None
    grad_clip: float | None = 1.0
    warmup_steps: int = 0
    schedule: Literal["cosine", "constant"] = "cosine"
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "val_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise TrainerError(f"TrainerConfig.{name}={getattr(self, name)} must be >= 1")
        if self.lr <= 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise TrainerError(
                f"need lr > 0, weight_decay >= 0, warmup_steps >= 0; got lr={self.lr}, "
                f"weight_decay={self.weight_decay}, warmup_steps={self.warmup_steps}"
            )
        if self.schedule not in ("cosine", "constant"):
            raise TrainerError(f"TrainerConfig.schedule={self.schedule!r} is not 'cosine' or 'constant'")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise TrainerError(f"TrainerConfig.grad_clip={self.grad_clip} must be > 0 or None")


def _config_dict(config: Any) -> dict[str, Any]:
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise CheckpointError(f"policy.config is a {type(config).__name__}, not a config dataclass instance")
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _build_config(config_cls: type, data: dict[str, Any]) -> Any:
    """The config dataclass from its JSON dict; nested config dataclasses (e.g. LegatoConfig's
    `flow`) are rebuilt from their own dicts."""
    hints = typing.get_type_hints(config_cls)
    values = {}
    for key, value in data.items():
        kind = hints.get(key)
        if isinstance(value, dict) and dataclasses.is_dataclass(kind):
            values[key] = _build_config(kind, value)
        else:
            values[key] = _tuples(value)
    return config_cls(**values)


def _tuples(value: Any) -> Any:
    """JSON lists back to the tuples a frozen config holds."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{path}: no such checkpoint file") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: not a readable JSON file ({exc})") from exc
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return safetensors.torch.load_file(str(path))
    except FileNotFoundError as exc:
        raise CheckpointError(f"{path}: no such checkpoint file") from exc
    except Exception as exc:  # safetensors raises its own SafetensorError and OSError variants
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc


def _write_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    safetensors.torch.save_file({k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}, str(path))


def save_checkpoint(policy: ChunkPolicy, path: str | Path) -> Path:
    """Write `policy`'s weights and config into the directory `path` (created); returns it."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    meta = {
        "format": CHECKPOINT_FORMAT,
        "policy_class": type(policy).__name__,
        "config_class": type(policy.config).__name__,
        "config": _config_dict(policy.config),
    }
    _write_tensors(policy.state_dict(), path / "model.safetensors")
    (path / "config.json").write_text(json.dumps(meta, indent=2) + "\n")
    return path


def _config_class(policy_cls: type[ChunkPolicy]) -> type:
    try:
        hint = typing.get_type_hints(policy_cls.__init__).get("config")
    except NameError as exc:
        raise CheckpointError(f"{policy_cls.__name__}.__init__'s annotations do not resolve ({exc})") from exc
    if hint is None or not dataclasses.is_dataclass(hint):
        raise CheckpointError(
            f"{policy_cls.__name__}.__init__ has no `config` argument annotated with a config dataclass"
        )
    return hint


def _read_meta(path: Path, policy_cls: type[ChunkPolicy]) -> tuple[dict[str, Any], type]:
    meta_path = path / "config.json"
    meta = _read_json(meta_path)
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{meta_path}: format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    if meta.get("policy_class") != policy_cls.__name__:
        stored = meta.get("policy_class")
        raise CheckpointError(f"{meta_path}: holds a {stored!r} checkpoint, not {policy_cls.__name__!r}")
    config_cls = _config_class(policy_cls)
    if meta.get("config_class") != config_cls.__name__ or not isinstance(meta.get("config"), dict):
        stored = meta.get("config_class")
        raise CheckpointError(f"{meta_path}: config class {stored!r}, expected {config_cls.__name__!r}")
    return meta, config_cls


def _load_weights(policy: nn.Module, path: Path) -> None:
    weights_path = path / "model.safetensors"
    tensors = _read_tensors(weights_path)
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        built = f"{type(policy).__name__} built from {path / 'config.json'}"
        raise CheckpointError(f"{weights_path}: weights do not match {built}: {exc}") from exc


def load_checkpoint(path: str | Path, policy_cls: type[ChunkPolicy]) -> ChunkPolicy:
    """Rebuild a `policy_cls` from the checkpoint directory `path` (see module docstring)."""
    path = Path(path)
    meta, config_cls = _read_meta(path, policy_cls)
    known = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(meta["config"]) - known)
    if unknown:
        raise CheckpointError(f"{path / 'config.json'}: fields {unknown} are not in {config_cls.__name__}")
    try:
        config = _build_config(config_cls, meta["config"])
    except (TypeError, ValueError) as exc:
        name = config_cls.__name__
        raise CheckpointError(f"{path / 'config.json'}: {name} rejects the stored config: {exc}") from exc
    policy = policy_cls(config)
    _load_weights(policy, path)
    return policy


class _LossModule(nn.Module):
    """Routes `policy.loss` through forward() so DistributedDataParallel can hook it."""

    def __init__(self, policy: ChunkPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, batch: PolicyBatch, generator: torch.Generator) -> torch.Tensor:
        return self.policy.loss(batch, generator=generator)


class Trainer:
    """Trains a ChunkPolicy on `policy.loss` with AdamW.

    Args:
        policy: the policy (moved to config.device).
        train_batches: see `Batches`.
        val_batches: a re-iterable of PolicyBatch for the validation loss (rank 0), or None.
        config: TrainerConfig.
        resume_from: a training checkpoint directory: weights, optimizer state and step; its
            policy class and config must match `policy`'s.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        train_batches: Batches,
        val_batches: Iterable[PolicyBatch] | None = None,
        config: TrainerConfig = TrainerConfig(),
        *,
        resume_from: str | Path | None = None,
    ):
        self.config = config
        self.device = torch.device(config.device)
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        if self.world_size > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.policy = policy.to(self.device)
        self.train_batches, self.val_batches = train_batches, val_batches
        decay = [p for p in policy.parameters() if p.requires_grad and p.ndim >= 2]
        no_decay = [p for p in policy.parameters() if p.requires_grad and p.ndim < 2]
        groups = [{"params": decay, "weight_decay": config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
        self.optimizer = torch.optim.AdamW([g for g in groups if g["params"]], lr=config.lr, fused=True)
        self.step = 0
        self.history: list[dict[str, float]] = []
        if resume_from is not None:
            self._resume(Path(resume_from))
        self.model: nn.Module = _LossModule(policy)
        if self.world_size > 1:
            # DDP broadcasts rank 0's parameters, so every rank starts from the same weights.
            self.model = nn.parallel.DistributedDataParallel(self.model)
        self._items: Iterable[PolicyBatch] | None = None
        self._consumed = 0

    def _generators(self, step: int) -> tuple[torch.Generator, torch.Generator]:
        """(data, loss) generators of one update step on this rank."""
        data_seed, loss_seed = np.random.SeedSequence([self.config.seed, self.rank, step]).generate_state(2)
        data = torch.Generator().manual_seed(int(data_seed))
        return data, torch.Generator(device=self.device).manual_seed(int(loss_seed))

    def _next_item(self) -> PolicyBatch:
        for _ in range(2):
            if self._items is None:
                self._items = iter(self.train_batches)
            try:
                item = next(self._items)
                self._consumed += 1
                return item
            except StopIteration:
                if iter(self.train_batches) is self.train_batches:
                    break  # a one-shot iterator: it cannot start over
                self._items = None
        raise TrainerError(
            f"train_batches ran out after {self._consumed} batches; pass a list, a DataLoader or a callable"
        )

    def _train_batch(self, step: int, generator: torch.Generator) -> PolicyBatch:
        if callable(self.train_batches):
            return self.train_batches(generator, self.config.batch_size)
        wanted = step * self.world_size + self.rank  # this rank's item of this step
        while self._consumed < wanted:
            self._next_item()
        item = self._next_item()
        for _ in range(self.world_size - 1 - self.rank):
            self._next_item()
        return item

    def _lr(self, step: int) -> float:
        c = self.config
        if step < c.warmup_steps:
            return c.lr * (step + 1) / c.warmup_steps
        if c.schedule == "constant":
            return c.lr
        progress = (step - c.warmup_steps) / max(1, c.steps - c.warmup_steps)
        return c.lr * 0.5 * (1.0 + math.cos(math.pi * progress))

    def fit(self) -> list[dict[str, float]]:
        """Train up to config.steps; returns the log records ({"step", "loss", "lr"} and
        {"step", "val_loss"}), also appended to out_dir/log.jsonl by rank 0."""
        c = self.config
        self.policy.train()
        show = c.progress and self.rank == 0
        bar = tqdm(total=c.steps, initial=self.step, disable=not show, desc=type(self.policy).__name__)
        window: list[torch.Tensor] = []
        while self.step < c.steps:
            data_gen, loss_gen = self._generators(self.step)
            batch = self._train_batch(self.step, data_gen).to(self.device)
            lr = self._lr(self.step)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
            loss = self.model(batch, loss_gen)
            if not torch.isfinite(loss):
                raise TrainerError(f"loss is {loss.item()} at step {self.step}")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if c.grad_clip is not None:
                nn.utils.clip_grad_norm_(self.policy.parameters(), c.grad_clip)
            self.optimizer.step()
            self.step += 1
            bar.update(1)
            window.append(loss.detach())
            last = self.step == c.steps
            if self.step % c.log_every == 0 or last:
                mean = torch.stack(window).mean()
                if self.world_size > 1:
                    dist.all_reduce(mean)
                    mean /= self.world_size
                window = []
                bar.set_postfix(loss=f"{mean.item():.4g}")
                self._log({"step": self.step, "loss": mean.item(), "lr": lr})
            if self.rank == 0 and self.val_batches is not None and (self.step % c.val_every == 0 or last):
                self._log({"step": self.step, "val_loss": self.validate()})
            if self.rank == 0 and c.out_dir is not None and (self.step % c.checkpoint_every == 0 or last):
                self.save(Path(c.out_dir) / f"step_{self.step:07d}")
        bar.close()
        return self.history

    def validate(self) -> float:
        """Mean loss over val_batches (sample-weighted), with loss noise seeded from config.seed."""
        if self.val_batches is None:
            raise TrainerError("validate() needs val_batches")
        generator = torch.Generator(device=self.device).manual_seed(self.config.seed)
        total, count = 0.0, 0
        self.policy.eval()
        with torch.no_grad():
            for batch in self.val_batches:
                total += self.policy.loss(batch.to(self.device), generator=generator).item() * batch.batch_size
                count += batch.batch_size
        self.policy.train()
        if count == 0:
            raise TrainerError("val_batches is empty")
        return total / count

    def _log(self, record: dict[str, float]) -> None:
        if self.rank != 0:
            return
        self.history.append(record)
        if self.config.out_dir is not None:
            Path(self.config.out_dir).mkdir(parents=True, exist_ok=True)
            with open(Path(self.config.out_dir) / "log.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")

    def save(self, path: str | Path) -> Path:
        """A training checkpoint: the policy (see save_checkpoint), optimizer state and step."""
        path = save_checkpoint(self.policy, path)
        state = self.optimizer.state_dict()
        tensors, scalars = {}, {}
        for index, entries in state["state"].items():
            for name, value in entries.items():
                if isinstance(value, torch.Tensor):
                    tensors[f"{index}.{name}"] = value
                else:
                    scalars[f"{index}.{name}"] = value
        _write_tensors(tensors, path / "optimizer.safetensors")
        meta = {
            "step": self.step,
            "trainer_config": dataclasses.asdict(self.config),
            "param_groups": state["param_groups"],
            "scalar_state": scalars,
        }
        (path / "trainer.json").write_text(json.dumps(meta, indent=2) + "\n")
        return path

    def _resume(self, path: Path) -> None:
        meta, _ = _read_meta(path, type(self.policy))
        mine = _config_dict(self.policy.config)
        differing = sorted(k for k in set(mine) | set(meta["config"]) if mine.get(k) != meta["config"].get(k))
        if differing:
            raise CheckpointError(f"{path / 'config.json'}: config differs from the policy's in {differing}")
        _load_weights(self.policy, path)
        trainer_path = path / "trainer.json"
        trainer = _read_json(trainer_path)
        tensors = _read_tensors(path / "optimizer.safetensors")
        try:
            state: dict[int, dict[str, Any]] = {}
            for key, value in [*tensors.items(), *trainer["scalar_state"].items()]:
                index, name = key.split(".", 1)
                state.setdefault(int(index), {})[name] = value
            groups = [{k: _tuples(v) if k != "params" else v for k, v in g.items()} for g in trainer["param_groups"]]
            self.optimizer.load_state_dict({"state": state, "param_groups": groups})
            self.step = int(trainer["step"])
        except (KeyError, ValueError, TypeError) as exc:
            raise CheckpointError(f"{trainer_path}: optimizer state does not fit this policy ({exc})") from exc
