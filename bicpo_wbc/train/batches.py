"""(request r, delay k) training pairs from demonstrations, as PolicyBatch tensors.

This module and `bicpo_wbc.policy_source` are the one boundary between the control side (numpy
float64) and the policy side (torch float32). Both build the same inputs, from the same
`PairLayout`, so a policy sees at deployment exactly what it was trained on:

    history   T steps at stride s cycles, ending at the request cycle r (left-padded, masked):
              object tokens (N_obj, d_v), proprio ([q; v], or q alone: PairLayout.proprio) and
              the command executed before the step (servo.command = u_{t-1}); proprio,
              commands and the real object rows normalized (padding rows stay zero)
    handoff   [h_{r+k}; dh] of the frozen rollout of servo state r through action[r : r+k]
    target    H actions from r + k ("handoff" alignment: BICPO-VLA) or from r ("request"
              alignment: the flow-matching hosts, whose first k entries are skipped at run
              time), normalized; past the episode's end the last action is held
    prefix    "request" alignment: the outgoing actions aligned to the chunk's slots (the
              executed actions from r on), normalized; Legato and RTC condition on them
    referents the object-token rows the instruction names (`bicpo_wbc.train.referents`), at the
              request step; a training label, like target

Actions are task-space (controllers.ik layout) or joint-space, by `PairLayout.action_space`.

`build_pairs` normalizes each episode's cycles once (`Frames`) and keeps per pair only its
(episode, r, k), its rolled handoff features and its referents; `Pairs.batch` gathers a batch's
history, target and prefix rows from the frames when it is drawn. The full Panda data (about
530 000 pairs of 2 655 episodes) then holds one copy of its cycles instead of T history steps
and 2H actions per pair.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

from bicpo_wbc.data import Dataset
from bicpo_wbc.errors import BicpoError
from bicpo_wbc.rollout import HandoffRollout
from bicpo_wbc.train.referents import named_objects
from controllers.task_space import ARM_DIM, task_space_chunk, task_space_layout
from controllers.timing import ServoState
from policies.base import PolicyBatch
from policies.encoders import WordTokenizer
from robots.model import Robot
from robots.spec import RobotSpec

#: The proprio features a PairLayout knows (see `PairLayout.proprio`).
PROPRIO_KINDS = ("position_velocity", "position", "position_pose")

#: Smallest standard deviation used to normalize a feature (constant features stay finite).
STD_FLOOR = 1e-2

#: Smallest standard deviation of a task-space action's 6D rotation entries (unitless). The
#: demonstrations hold the end effector's orientation almost constant, and the expert's few
#: degrees of rotation while recovering (correction episodes) would otherwise weigh in the loss
#: like centimetres of position. 0.05 is about 3 degrees.
ROTATION_STD_FLOOR = 5e-2


class PairError(BicpoError, ValueError):
    """Inconsistent training-pair layout or data."""


@dataclass(frozen=True)
class PairLayout:
    """How requests become policy inputs.

    Attributes:
        horizon: H, actions per chunk.
        history: T, history steps.
        stride: s, cycles between history steps (the executor's request interval).
        delays: the delays k pairs are built for.
        action_space: "task" (end-effector poses + gripper) or "joint" (channel positions).
        alignment: "handoff" (chunk starts at r + k) or "request" (chunk starts at r).
        max_instruction: L, instruction tokens.
        proprio: "position_velocity" ([q; v], d_p = 2n), "position" (q, d_p = n) or
            "position_pose" ([q; x(q)], d_p = n + d_a: q and the task-space pose its forward
            kinematics reach, in the action layout and normalized like task-space actions;
            action_space "task" only). Without the measured velocity a policy cannot copy the
            motion it is in from its input, and its own small deviations in closed loop do not
            read as a different behavior; the pose puts the end effector in the object tokens'
            world frame, so that where to go next is a difference of inputs, not a learned
            forward kinematics.
    """

    horizon: int = 16
    history: int = 4
    stride: int = 8
    delays: tuple[int, ...] = (3, 4, 5)
    action_space: Literal["task", "joint"] = "task"
    alignment: Literal["handoff", "request"] = "handoff"
    max_instruction: int = 16
    proprio: Literal["position_velocity", "position", "position_pose"] = "position_velocity"

    def __post_init__(self):
        if self.horizon < 2 or self.horizon % 2:
            raise PairError(f"horizon H = {self.horizon}: must be even and >= 2")
        if self.history < 1 or self.stride < 1 or not self.delays or min(self.delays) < 1:
            raise PairError(f"history {self.history}, stride {self.stride}, delays {self.delays}: must be >= 1")
        if self.action_space not in ("task", "joint") or self.alignment not in ("handoff", "request"):
            raise PairError(f"action_space {self.action_space!r} / alignment {self.alignment!r} unknown")
        if self.proprio not in PROPRIO_KINDS:
            raise PairError(f"proprio {self.proprio!r} unknown; known: {', '.join(PROPRIO_KINDS)}")
        if self.proprio == "position_pose" and self.action_space != "task":
            raise PairError("proprio 'position_pose' is normalized like task-space actions: needs action_space 'task'")

    def proprio_dim(self, spec: RobotSpec) -> int:
        """d_p, the proprio features per history step of a robot."""
        n = spec.n
        return {"position_velocity": 2 * n, "position": n, "position_pose": n + task_space_layout(spec).dim}[self.proprio]

    def proprio_features(self, state: np.ndarray, normalizer: "Normalizer", robot: Robot) -> np.ndarray:
        """Normalized proprio features (m, d_p) of measured states [q; v] (m, 2n)."""
        features = normalizer.proprio(state)
        n = state.shape[-1] // 2
        if self.proprio == "position_velocity":
            return features
        if self.proprio == "position":
            return features[:, :n]
        # a measured position may lie a rounding error (float32 storage) or a contact's push past
        # its limit, where the forward kinematics refuse it: the pose at the limit stands in
        q = np.clip(state[:, :n], robot.spec.position_min, robot.spec.position_max)
        return np.concatenate([features[:, :n], normalizer.actions(task_space_chunk(robot, q))], axis=1)


@dataclass(frozen=True)
class Normalizer:
    """Affine normalization (x - mean) / std of actions, proprio, commands and object tokens,
    from dataset statistics.

    object_mean, object_std: (d_v,) statistics of one object token, pooled over every real object
    row of the dataset; None (bundles trained before they existed) leaves the tokens raw.
    handoff_mean, handoff_std: (6n,) statistics of the rolled handoff features [h_{r+k}; dh]
    over the training pairs (`with_handoff_stats`); None leaves them raw. Raw, the features mix
    radians, rad/s and rad/s^2: accelerations of up to 20 rad/s^2 (40 in dh) beside positions
    and displacements of a few hundredths, so the projector's layer norms saw mostly the
    acceleration.
    """

    action_mean: np.ndarray
    action_std: np.ndarray
    proprio_mean: np.ndarray
    proprio_std: np.ndarray
    command_mean: np.ndarray
    command_std: np.ndarray
    object_mean: np.ndarray | None = None
    object_std: np.ndarray | None = None
    handoff_mean: np.ndarray | None = None
    handoff_std: np.ndarray | None = None

    @classmethod
    def from_stats(cls, stats: dict, action_space: str) -> "Normalizer":
        """Actions, proprio and commands from a dataset's stats.json (objects left raw); the
        action floor is STD_FLOOR, ROTATION_STD_FLOOR on task-space rotation entries."""
        column = "action.task" if action_space == "task" else "action"

        def pair(name, floor=STD_FLOOR):
            return np.array(stats[name]["mean"]), np.maximum(np.array(stats[name]["std"]), floor)

        (am, asd), (pm, psd) = pair(column, _action_floor(stats, column)), pair("observation.state")
        cm, csd = pair("action")
        return cls(am, asd, pm, psd, cm, csd)

    @classmethod
    def from_dataset(cls, dataset: Dataset, action_space: str, n_objects: int) -> "Normalizer":
        """`from_stats` of the dataset, plus object-token statistics pooled over its real object
        rows (the episodes' objects hold n_objects rows per frame, zero rows for padding)."""
        rows = [e.objects.reshape(e.length * n_objects, -1) for e in dataset.episodes]
        tokens = np.concatenate(rows) if rows else np.zeros((0, 1))
        real = tokens[np.any(tokens != 0, axis=1)].astype(np.float64)
        if not len(real):
            raise PairError(f"{dataset.root}: no object rows to normalize object tokens with")
        base = cls.from_stats(dataset.stats, action_space)
        return dataclasses.replace(base, object_mean=real.mean(0), object_std=np.maximum(real.std(0), STD_FLOOR))

    def with_handoff_stats(self, features: np.ndarray) -> "Normalizer":
        """This normalizer with handoff statistics from raw handoff features (P, 6n)."""
        if features.ndim != 2 or not len(features):
            raise PairError(f"handoff features of shape {features.shape}: expected (P > 0, 6n)")
        x = features.astype(np.float64)
        return dataclasses.replace(self, handoff_mean=x.mean(0), handoff_std=np.maximum(x.std(0), STD_FLOOR))

    def handoff(self, features: np.ndarray) -> np.ndarray:
        """Normalized handoff features (..., 6n) (raw without handoff statistics)."""
        return features if self.handoff_mean is None else (features - self.handoff_mean) / self.handoff_std

    def objects(self, tokens: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Normalized object tokens (..., N, d_v); rows where mask (..., N) is False stay zero."""
        if self.object_mean is None:
            return tokens
        return np.where(mask[..., None], (tokens - self.object_mean) / self.object_std, 0.0)

    def actions(self, x: np.ndarray) -> np.ndarray:
        return (x - self.action_mean) / self.action_std

    def unnormalize_actions(self, x: np.ndarray) -> np.ndarray:
        return x * self.action_std + self.action_mean

    def proprio(self, x: np.ndarray) -> np.ndarray:
        return (x - self.proprio_mean) / self.proprio_std

    def commands(self, x: np.ndarray) -> np.ndarray:
        return (x - self.command_mean) / self.command_std

    def to_json(self) -> str:
        return json.dumps({k: None if v is None else v.tolist() for k, v in asdict(self).items()})

    @classmethod
    def from_json(cls, text: str) -> "Normalizer":
        return cls(**{k: None if v is None else np.array(v) for k, v in json.loads(text).items()})


def _action_floor(stats: dict, column: str) -> np.ndarray:
    """Per-entry std floor of an action column: ROTATION_STD_FLOOR on the 6D rotation entries
    of task-space actions (d_a = ARM_DIM per arm: x, y, z, r6_0..5, gripper), else STD_FLOOR."""
    floor = np.full(len(stats[column]["std"]), STD_FLOOR)
    if column == "action.task":
        for offset in range(0, len(floor), ARM_DIM):
            floor[offset + 3 : offset + 9] = ROTATION_STD_FLOOR
    return floor


@dataclass(frozen=True)
class Frames:
    """The per-cycle inputs of a dataset's episodes, normalized once and concatenated over the
    episodes (F cycles in all, E episodes), from which `Pairs` assembles its batches.

    Attributes: visual (F, N, d_v) float32 (zero rows on padding), present (F, N) bool (real
    object rows), proprio (F, d_p) float32, executed (F, n) float32 (servo.command, u_{t-1}),
    actions (F, d_a) float32; instruction (E, L) int64 and instruction_mask (E, L) bool;
    start (E,) int64, each episode's first row, and length (E,) int64, its cycles.
    """

    visual: np.ndarray
    present: np.ndarray
    proprio: np.ndarray
    executed: np.ndarray
    actions: np.ndarray
    instruction: np.ndarray
    instruction_mask: np.ndarray
    start: np.ndarray
    length: np.ndarray


@dataclass(frozen=True)
class Pairs:
    """Training pairs (P of them) as an index into the episodes' frames: a batch's history,
    target and prefix rows are gathered when it is asked for, so memory grows with the cycles
    of the data, not with P times a pair's T history steps and 2H actions.

    Attributes:
        frames: the episodes' per-cycle inputs (shared by splits and views).
        layout: the PairLayout the pairs were built for (T, s, H, alignment).
        episode: (P,) int64 episode of each pair (a row of frames.start).
        request: (P,) int64 the request cycle r within the episode.
        delay: (P,) int64 the delay k.
        handoff: (P, 6n) float32 rolled handoff features [h_{r+k}; dh].
        referents: (P, R) int64 the request step's object rows the instruction names (-1: none).
    """

    frames: Frames
    layout: PairLayout
    episode: np.ndarray
    request: np.ndarray
    delay: np.ndarray
    handoff: np.ndarray
    referents: np.ndarray

    def __len__(self) -> int:
        return self.episode.shape[0]

    def arrays(self, index: np.ndarray) -> dict[str, np.ndarray]:
        """The PolicyBatch fields of the pairs at `index` (B,) as numpy arrays, by name (see
        PolicyBatch for shapes): the history steps ending at r (`history_steps`), the target
        from r + k ("handoff" alignment) or r ("request"), the prefix from r, both holding the
        episode's last action past its end."""
        f, layout = self.frames, self.layout
        episode, request, delay = self.episode[index], self.request[index], self.delay[index]
        start, last = f.start[episode][:, None], (f.start[episode] + f.length[episode] - 1)[:, None]
        steps, valid = history_steps(request, layout)  # (B, T)
        rows = start + steps
        first = request + delay if layout.alignment == "handoff" else request
        horizon = np.arange(layout.horizon)
        return {
            "instruction": f.instruction[episode],
            "instruction_mask": f.instruction_mask[episode],
            "visual": f.visual[rows],
            "visual_mask": f.present[rows] & valid[..., None],
            "proprio": f.proprio[rows],
            "executed": f.executed[rows],
            "history_mask": valid,
            "handoff": self.handoff[index],
            "prefix": f.actions[np.minimum(start + request[:, None] + horizon, last)],
            "delay": delay,
            "target": f.actions[np.minimum(start + first[:, None] + horizon, last)],
            "referents": self.referents[index],
        }

    def batch(self, index: np.ndarray) -> PolicyBatch:
        """The pairs at `index` as a PolicyBatch (torch float32 / int64 / bool)."""
        return PolicyBatch(**{name: torch.from_numpy(value) for name, value in self.arrays(index).items()})

    def sampler(self, history_dropout: float = 0.0):
        """A trainer batch source: (generator, batch_size) -> PolicyBatch of random pairs.

        history_dropout: the share of sampled pairs whose history is cut to its last step (the
        request's own observation; the earlier steps masked as at an episode's start), so that
        the policy learns to read the behavior from the instruction and the scene, not only
        from the motion its history shows."""
        if not 0.0 <= history_dropout <= 1.0:
            raise PairError(f"history_dropout = {history_dropout}, expected a share in [0, 1]")

        def sample(generator: torch.Generator, batch_size: int) -> PolicyBatch:
            index = torch.randint(len(self), (batch_size,), generator=generator).numpy()
            batch = self.batch(index)
            if history_dropout == 0.0:
                return batch
            cut = torch.rand(batch_size, generator=generator) < history_dropout  # (B,)
            keep = torch.ones_like(batch.history_mask)
            keep[cut, :-1] = False
            return dataclasses.replace(
                batch, history_mask=batch.history_mask & keep, visual_mask=batch.visual_mask & keep[..., None]
            )

        return sample

    def batches(self, batch_size: int) -> "PairBatches":
        """All pairs, in order, as PolicyBatches of up to `batch_size` (for validation),
        assembled one at a time as they are iterated."""
        return PairBatches(self, batch_size)

    def split(self, validation_fraction: float, seed: int) -> tuple["Pairs", "Pairs"]:
        """Random (train, validation) split of the pairs (sharing the frames)."""
        order = np.random.default_rng(seed).permutation(len(self))
        cut = max(1, int(round(len(self) * validation_fraction)))
        return self.subset(order[cut:]), self.subset(order[:cut])

    def subset(self, index: np.ndarray) -> "Pairs":
        """The pairs at `index` (sharing the frames)."""
        per_pair = {name: getattr(self, name)[index] for name in ("episode", "request", "delay", "handoff", "referents")}
        return dataclasses.replace(self, **per_pair)


@dataclass(frozen=True)
class PairBatches:
    """A re-iterable of a Pairs' batches, in order, `batch_size` pairs each (the last fewer)."""

    pairs: Pairs
    batch_size: int

    def __len__(self) -> int:
        return -(-len(self.pairs) // self.batch_size)

    def __iter__(self):
        for i in range(0, len(self.pairs), self.batch_size):
            yield self.pairs.batch(np.arange(i, min(i + self.batch_size, len(self.pairs))))


#: The PolicyBatch inputs of one request (everything but the training target), in field order.
INPUT_FIELDS = ("instruction", "instruction_mask", "visual", "visual_mask", "proprio", "executed", "history_mask",
                "handoff", "prefix", "delay")  # fmt: skip


def with_handoff_normalized(pairs: Pairs, normalizer: Normalizer) -> tuple[Pairs, Normalizer]:
    """Pairs built with raw handoff features (a normalizer without handoff statistics), and that
    normalizer: the pairs with their handoff features normalized by their own statistics, and
    the normalizer holding them (what a policy trained on these pairs must be deployed with)."""
    if normalizer.handoff_mean is not None:
        raise PairError("the pairs' handoff features are normalized already")
    fitted = normalizer.with_handoff_stats(pairs.handoff)
    return dataclasses.replace(pairs, handoff=fitted.handoff(pairs.handoff).astype(np.float32)), fitted


def history_steps(request: int | np.ndarray, layout: PairLayout) -> tuple[np.ndarray, np.ndarray]:
    """Cycles (..., T) of the history steps ending at `request` (an int or an array (...,)),
    clamped at 0, and their mask."""
    steps = np.asarray(request)[..., None] - layout.stride * np.arange(layout.history - 1, -1, -1)
    return np.maximum(steps, 0), steps >= 0


def build_pairs(
    dataset: Dataset,
    robot: Robot,
    tokenizer: WordTokenizer,
    normalizer: Normalizer,
    layout: PairLayout,
    *,
    request_stride: int = 2,
    n_objects: int,
) -> Pairs:
    """Every (r, k) pair: r on a `request_stride` grid, k in layout.delays, r + k in the episode,
    and the target's first action the expert's (its cycle >= the episode's labelled_from).
    The frames are normalized once; each pair keeps its rolled handoff features and referents."""
    rollout = HandoffRollout(robot)
    n = robot.spec.n
    lengths = np.array([e.length for e in dataset.episodes], dtype=np.int64)
    if not len(lengths):
        raise PairError("the dataset yields no training pairs (it holds no episodes)")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    first = dataset.episodes[0]
    d_a = (first.task_action if layout.action_space == "task" else first.action).shape[1]
    total, d_v = int(lengths.sum()), first.objects.shape[1] // n_objects
    frames = Frames(
        visual=np.empty((total, n_objects, d_v), np.float32),
        present=np.empty((total, n_objects), bool),
        proprio=np.empty((total, layout.proprio_dim(robot.spec)), np.float32),
        executed=np.empty((total, n), np.float32),
        actions=np.empty((total, d_a), np.float32),
        instruction=np.empty((len(lengths), layout.max_instruction), np.int64),
        instruction_mask=np.empty((len(lengths), layout.max_instruction), bool),
        start=starts,
        length=lengths,
    )
    columns = {name: [] for name in ("episode", "request", "delay", "handoff", "referents")}
    for e, episode in enumerate(dataset.episodes):
        rows = slice(starts[e], starts[e] + episode.length)
        actions = episode.task_action if layout.action_space == "task" else episode.action
        ids, mask = tokenizer.encode([episode.instruction], length=layout.max_instruction)
        frames.instruction[e], frames.instruction_mask[e] = ids[0].numpy(), mask[0].numpy()
        objects = episode.objects.reshape(episode.length, n_objects, -1)
        present = np.any(objects != 0, axis=-1)  # (length, N)
        frames.visual[rows] = normalizer.objects(objects, present)
        frames.present[rows] = present
        frames.proprio[rows] = layout.proprio_features(episode.state, normalizer, robot)
        frames.executed[rows] = normalizer.commands(episode.servo_command)
        frames.actions[rows] = normalizer.actions(actions)
        for k in layout.delays:
            for r in range(0, episode.length - k, request_stride):
                start = r + k if layout.alignment == "handoff" else r
                if start < episode.labelled_from:
                    continue
                state = ServoState(
                    q=episode.servo_q[r], v=episode.servo_v[r], a=episode.servo_a[r], command=episode.servo_command[r]
                )
                handoff = rollout.roll(state, episode.action[r : r + k])
                columns["episode"].append(e)
                columns["request"].append(r)
                columns["delay"].append(k)
                columns["handoff"].append(normalizer.handoff(handoff.features).astype(np.float32))
                columns["referents"].append(named_objects(episode.instruction, objects[r], present[r]))
    if not columns["episode"]:
        raise PairError("the dataset yields no training pairs (episodes shorter than the delays?)")
    per_pair = {name: np.array(values, dtype=np.int64) for name, values in columns.items() if name != "handoff"}
    handoff = np.stack(columns["handoff"])
    if handoff.shape[1] != 6 * n:
        raise PairError(f"handoff features have width {handoff.shape[1]}, expected {6 * n}")
    return Pairs(frames=frames, layout=layout, handoff=handoff, **per_pair)
