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
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch

from bicpo_wbc.data import Dataset
from bicpo_wbc.rollout import HandoffRollout
from bicpo_wbc.train.referents import named_objects
from controllers.ik import ARM_DIM, task_space_chunk, task_space_layout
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


class PairError(ValueError):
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
class Pairs:
    """Every training pair of a dataset as stacked arrays (P pairs).

    Attributes: instruction (P, L) int64, instruction_mask (P, L) bool, visual (P, T, N, d_v),
    visual_mask (P, T, N), proprio (P, T, d_p), executed (P, T, n), history_mask (P, T),
    handoff (P, 6n), prefix (P, H, d_a), delay (P,), target (P, H, d_a), referents (P, R) int64
    (-1 where a slot names nothing); float32 where float.
    """

    instruction: np.ndarray
    instruction_mask: np.ndarray
    visual: np.ndarray
    visual_mask: np.ndarray
    proprio: np.ndarray
    executed: np.ndarray
    history_mask: np.ndarray
    handoff: np.ndarray
    prefix: np.ndarray
    delay: np.ndarray
    target: np.ndarray
    referents: np.ndarray

    def __len__(self) -> int:
        return self.target.shape[0]

    def batch(self, index: np.ndarray) -> PolicyBatch:
        """The pairs at `index` as a PolicyBatch (torch float32 / int64 / bool)."""
        t = {name: torch.from_numpy(np.ascontiguousarray(getattr(self, name)[index])) for name in _FIELDS}
        return PolicyBatch(**t)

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

    def batches(self, batch_size: int) -> list[PolicyBatch]:
        """All pairs, in order, as PolicyBatches of up to `batch_size` (for validation)."""
        return [self.batch(np.arange(i, min(i + batch_size, len(self)))) for i in range(0, len(self), batch_size)]

    def split(self, validation_fraction: float, seed: int) -> tuple["Pairs", "Pairs"]:
        """Random (train, validation) split of the pairs."""
        order = np.random.default_rng(seed).permutation(len(self))
        cut = max(1, int(round(len(self) * validation_fraction)))
        pick = lambda idx: Pairs(**{n: getattr(self, n)[idx] for n in _FIELDS})  # noqa: E731
        return pick(order[cut:]), pick(order[:cut])


#: The PolicyBatch inputs of one request (everything but the training target), in field order.
INPUT_FIELDS = ("instruction", "instruction_mask", "visual", "visual_mask", "proprio", "executed", "history_mask",
                "handoff", "prefix", "delay")  # fmt: skip
_FIELDS = (*INPUT_FIELDS, "target", "referents")


def with_handoff_normalized(pairs: Pairs, normalizer: Normalizer) -> tuple[Pairs, Normalizer]:
    """Pairs built with raw handoff features (a normalizer without handoff statistics), and that
    normalizer: the pairs with their handoff features normalized by their own statistics, and
    the normalizer holding them (what a policy trained on these pairs must be deployed with)."""
    if normalizer.handoff_mean is not None:
        raise PairError("the pairs' handoff features are normalized already")
    fitted = normalizer.with_handoff_stats(pairs.handoff)
    return dataclasses.replace(pairs, handoff=fitted.handoff(pairs.handoff).astype(np.float32)), fitted


def history_steps(request: int, layout: PairLayout) -> tuple[np.ndarray, np.ndarray]:
    """Cycles (T,) of the history steps ending at `request`, clamped at 0, and their mask."""
    steps = request - layout.stride * np.arange(layout.history - 1, -1, -1)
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
    and the target's first action the expert's (its cycle >= the episode's labelled_from)."""
    rollout = HandoffRollout(robot)
    n, H = robot.spec.n, layout.horizon
    rows = {name: [] for name in _FIELDS}
    for episode in dataset.episodes:
        actions = episode.task_action if layout.action_space == "task" else episode.action
        ids, mask = tokenizer.encode([episode.instruction], length=layout.max_instruction)
        objects = episode.objects.reshape(episode.length, n_objects, -1)
        present = np.any(objects != 0, axis=-1)  # (length, N)
        proprio = layout.proprio_features(episode.state, normalizer, robot)  # (length, d_p)
        for k in layout.delays:
            for r in range(0, episode.length - k, request_stride):
                start = r + k if layout.alignment == "handoff" else r
                if start < episode.labelled_from:
                    continue
                steps, valid = history_steps(r, layout)
                state = ServoState(
                    q=episode.servo_q[r], v=episode.servo_v[r], a=episode.servo_a[r], command=episode.servo_command[r]
                )
                handoff = rollout.roll(state, episode.action[r : r + k])
                index = np.minimum(np.arange(start, start + H), episode.length - 1)
                prefix_index = np.minimum(np.arange(r, r + H), episode.length - 1)
                rows["instruction"].append(ids[0].numpy())
                rows["instruction_mask"].append(mask[0].numpy())
                rows["visual"].append(normalizer.objects(objects[steps], present[steps]))
                rows["visual_mask"].append(present[steps] & valid[:, None])
                rows["proprio"].append(proprio[steps])
                rows["executed"].append(normalizer.commands(episode.servo_command[steps]))
                rows["history_mask"].append(valid)
                rows["handoff"].append(normalizer.handoff(handoff.features))
                rows["prefix"].append(normalizer.actions(actions[prefix_index]))
                rows["delay"].append(k)
                rows["target"].append(normalizer.actions(actions[index]))
                rows["referents"].append(named_objects(episode.instruction, objects[r], present[r]))
    if not rows["target"]:
        raise PairError("the dataset yields no training pairs (episodes shorter than the delays?)")
    dtypes = {"instruction": np.int64, "instruction_mask": bool, "visual_mask": bool, "history_mask": bool,
              "delay": np.int64, "referents": np.int64}  # fmt: skip
    arrays = {name: np.stack(values).astype(dtypes.get(name, np.float32)) for name, values in rows.items()}
    if arrays["handoff"].shape[1] != 6 * n:
        raise PairError(f"handoff features have width {arrays['handoff'].shape[1]}, expected {6 * n}")
    return Pairs(**arrays)
