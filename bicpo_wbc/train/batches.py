"""(request r, delay k) training pairs from demonstrations, as PolicyBatch tensors.

This module and `bicpo_wbc.runtime.source` are the one boundary between the control side (numpy
float64) and the policy side (torch float32). Both build the same inputs, from the same
`PairLayout` and `Normalizer` (`bicpo_wbc.runtime.features`), so a policy sees at deployment
exactly what it was trained on:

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

`build_pairs` normalizes each episode's cycles once (`Frames`) and keeps per pair only its
(episode, r, k), its rolled handoff features and its referents; `Pairs.batch` gathers a batch's
history, target and prefix rows from the frames when it is drawn. The full Panda data (about
530 000 pairs of 2 655 episodes) then holds one copy of its cycles instead of T history steps
and 2H actions per pair.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from bicpo_wbc.data import Dataset
from bicpo_wbc.runtime.features import STD_FLOOR, Normalizer, PairError, PairLayout
from bicpo_wbc.runtime.rollout import HandoffRollout
from bicpo_wbc.train.referents import named_objects
from controllers.timing import ServoState
from policies.base import PolicyBatch
from policies.encoders import WordTokenizer
from robots.model import Robot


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


def dataset_normalizer(dataset: Dataset, action_space: str, n_objects: int) -> Normalizer:
    """`Normalizer.from_stats` of the dataset, plus object-token statistics pooled over its real
    object rows (the episodes' objects hold n_objects rows per frame, zero rows for padding)."""
    rows = [e.objects.reshape(e.length * n_objects, -1) for e in dataset.episodes]
    tokens = np.concatenate(rows) if rows else np.zeros((0, 1))
    real = tokens[np.any(tokens != 0, axis=1)].astype(np.float64)
    if not len(real):
        raise PairError(f"{dataset.root}: no object rows to normalize object tokens with")
    base = Normalizer.from_stats(dataset.stats, action_space)
    return dataclasses.replace(base, object_mean=real.mean(0), object_std=np.maximum(real.std(0), STD_FLOOR))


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
