"""The policy input features of one request: how robot state, commands and object tokens become
the normalized tensors a policy was trained on.

`PairLayout` says how requests become policy inputs (chunk length H, history T at stride s,
delays, action space, alignment, proprio kind); `Normalizer` holds the affine statistics of
actions, proprio, commands, object tokens and handoff features. The lab's training pairs
(`bicpo_wbc.train.batches`) and the runtime's policy source (`bicpo_wbc.runtime.source`) build
their PolicyBatches from these two, so a policy sees at deployment exactly what it was trained
on. Actions are task-space (the `controllers.task_space` layout) or joint-space, by
`PairLayout.action_space`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from bicpo_wbc.errors import BicpoError
from controllers.task_space import ARM_DIM, task_space_chunk, task_space_layout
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
    """An inconsistent PairLayout, normalizer statistics or training-pair data."""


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
    row of the dataset (`bicpo_wbc.train.batches.dataset_normalizer`); None leaves the tokens
    raw (a bundle built without object statistics).
    handoff_mean, handoff_std: (6n,) statistics of the rolled handoff features [h_{r+k}; dh]
    over the training pairs (`with_handoff_stats`); None leaves them raw. Raw, the features mix
    radians, rad/s and rad/s^2: accelerations of tens of rad/s^2 beside positions and
    displacements of hundredths, so the projector's layer norms would see mostly the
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
