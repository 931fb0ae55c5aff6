"""Why a learned policy fails in closed loop: three measurements on fixed-seed episodes.

    python -m bicpo_wbc.diagnose --robot panda --bundle bicpo_wbc/checkpoints/panda/bicpo

1. Shadow (on the demonstrations' distribution): the scripted expert drives the robot; at every
   request the policy is asked too, from the same scene and history, and its chunk is compared
   with the expert's: mean end-effector position error over the chunk, m.
2. Instruction sensitivity, in the same shadow episodes: at every request the policy's chunk is
   generated again under the instruction with its first color word changed to each other color
   (the other objects of the scene); how far the chunk's last position moves, m. A policy that
   reads its target from the instruction moves it by about the distance between the objects; a
   policy that copies the motion its history shows barely moves it.
3. Closed loop: the policy drives; success, and the closest the fingers came to the target
   object, m.

Shadow and closed-loop episodes are the evaluation's episodes (`bicpo_wbc.evaluate`, seed
(seed, i)); every arm's end effector counts for the position error.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import robots
from bicpo_wbc.cli import non_negative_int, positive_int
from bicpo_wbc.episodes import expert_factory, run_episode
from bicpo_wbc.evaluate import POLICY_SECONDS, delay_schedule
from bicpo_wbc.runtime.bundle import Bundle, load_bundle
from bicpo_wbc.runtime.executor import ChunkRequest, FixedDelay
from bicpo_wbc.runtime.source import PolicySource, bundle_source, policy_ik_config
from bicpo_wbc.sim import make_scene, sample_task, scene_observer
from controllers.ik import ChunkIK, IKConfig
from controllers.task_space import task_space_layout

COLORS = ("red", "green", "blue")


@dataclass(frozen=True)
class Diagnosis:
    """Per-request and per-episode measurements (m).

    Attributes:
        shadow_error: (R,) mean position error of the policy's chunk against the expert's.
        instruction_shift: (R,) mean move of the chunk's last position under the other colors.
        closed_loop_success: (E,) closed-loop success per episode.
        closest_approach: (E,) closest finger-to-target distance per closed-loop episode.
    """

    shadow_error: np.ndarray
    instruction_shift: np.ndarray
    closed_loop_success: np.ndarray
    closest_approach: np.ndarray


def recolored(instruction: str) -> list[str]:
    """The instruction with its first color word replaced by each other color ([] without one)."""
    match = re.search(r"\b(" + "|".join(COLORS) + r")\b", instruction)
    if match is None:
        return []
    return [instruction[: match.start()] + c + instruction[match.end() :] for c in COLORS if c != match.group(1)]


class _Shadow:
    """A chunk source that returns the expert's chunks and measures the policy's beside them."""

    def __init__(self, expert, policy: PolicySource, bundle: Bundle, instruction: str, rows: dict, positions):
        self.alignment = expert.alignment
        self._expert, self._policy, self._bundle, self._rows = expert, policy, bundle, rows
        self._instruction, self._alternatives = instruction, recolored(instruction)
        self._positions = positions  # the task-space columns of every arm's x, y, z

    def _last_position(self, batch, instruction: str) -> np.ndarray:
        ids, mask = self._bundle.tokenizer.encode([instruction], length=self._bundle.layout.max_instruction)
        with torch.no_grad():
            condition = self._bundle.policy.condition(dataclasses.replace(batch, instruction=ids, instruction_mask=mask))
            chunk = self._bundle.policy.sample(condition, generator=torch.Generator().manual_seed(0))
        return self._bundle.normalizer.unnormalize_actions(chunk[0].double().numpy())[-1, self._positions]

    def __call__(self, request: ChunkRequest) -> np.ndarray:
        expert = self._expert(request)
        batch = self._policy.batch(request)
        with torch.no_grad():
            chunk = self._policy.policy.sample(self._policy.policy.condition(batch), generator=torch.Generator().manual_seed(0))
        chunk = self._policy.normalizer.unnormalize_actions(chunk[0].double().numpy())
        start = 0 if self._policy.alignment == "handoff" else request.delay
        n = min(expert.shape[0], chunk.shape[0] - start)
        error = np.linalg.norm((chunk[start : start + n] - expert[:n])[:, self._positions].reshape(n, -1, 3), axis=-1)
        self._rows["shadow"].append(float(error.mean()))
        if self._alternatives:
            base = self._last_position(batch, self._instruction)
            shifts = [np.linalg.norm((self._last_position(batch, text) - base).reshape(-1, 3), axis=-1).mean()
                      for text in self._alternatives]  # fmt: skip
            self._rows["shift"].append(float(np.mean(shifts)))
        return expert


def diagnose(bundle: Bundle, robot: str, *, episodes: int, seed: int = 0) -> Diagnosis:
    """Run the three measurements (see the module docstring) on `episodes` episodes.

    Raises:
        ValueError: the bundle's actions are not task-space poses (nothing to compare with the
            experts' chunks).
    """
    if bundle.layout.action_space != "task":
        raise ValueError(f"diagnose compares task-space chunks; this bundle's actions are {bundle.layout.action_space!r}")
    scene = make_scene(robot)
    arms = task_space_layout(scene.robot.spec).arms
    positions = np.concatenate([np.arange(arm.offset, arm.offset + 3) for arm in arms])
    rows: dict = {"shadow": [], "shift": []}
    expert_mapper = ChunkIK(scene.robot, IKConfig.for_robot(scene.robot.spec), table=scene.table).mapper("task")
    for i in range(episodes):
        rng = np.random.default_rng([seed, i])
        scene.reset(rng)
        task = sample_task(scene, rng)

        def factory(scene, task, rng, i=i):
            policy = bundle_source(bundle, scene_observer(scene), scene.robot, task.instruction, seed=i)
            return _Shadow(expert_factory()(scene, task, rng), policy, bundle, task.instruction, rows, positions)

        run_episode(scene, task, factory, expert_mapper, FixedDelay(4), bundle.layout.stride, POLICY_SECONDS[robot], rng)
    mapper = ChunkIK(scene.robot, policy_ik_config(robot), table=scene.table).mapper(
        bundle.layout.action_space, accept_infeasible=True
    )
    success, closest = [], []
    for i in range(episodes):
        rng = np.random.default_rng([seed, i])
        scene.reset(rng)
        task = sample_task(scene, rng)
        fingers = [list(g.fingers) for g in scene.grippers]
        nearest = [np.inf]

        def measure(cycle: int) -> None:
            target = scene.position(task.target)
            nearest[0] = min([nearest[0]] + [np.linalg.norm(scene.data.xpos[f].mean(0) - target) for f in fingers])

        result = run_episode(
            scene, task,
            lambda scene, task, rng, i=i: bundle_source(bundle, scene_observer(scene), scene.robot, task.instruction,
                                                        seed=seed * 100_003 + i),
            mapper, delay_schedule("random", np.random.default_rng([seed, i, 1])), bundle.layout.stride,
            POLICY_SECONDS[robot], rng, on_cycle=measure,
        )  # fmt: skip
        success.append(result.success[0])
        closest.append(nearest[0])
    return Diagnosis(np.array(rows["shadow"]), np.array(rows["shift"]), np.array(success), np.array(closest))


def report(diagnosis: Diagnosis) -> str:
    """A few lines of text: medians and means of each measurement."""
    d = diagnosis
    cm = lambda x: f"{100 * x:.2f} cm"  # noqa: E731
    return "\n".join([
        f"shadow chunk error (policy vs expert, {d.shadow_error.size} requests): median {cm(np.median(d.shadow_error))}, "
        f"mean {cm(d.shadow_error.mean())}",
        f"instruction sensitivity (last position moved when the color word changes): median "
        f"{cm(np.median(d.instruction_shift))}, mean {cm(d.instruction_shift.mean())}",
        f"closed loop: {int(d.closed_loop_success.sum())}/{d.closed_loop_success.size} succeeded; closest approach "
        f"to the target median {cm(np.median(d.closest_approach))}",
    ])  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Shadow error, instruction sensitivity and closed-loop approach.")
    parser.add_argument("--robot", choices=robots.available_robots(), default="panda")
    parser.add_argument("--bundle", required=True, type=Path)
    parser.add_argument("--episodes", type=positive_int, default=10)
    parser.add_argument("--seed", type=non_negative_int, default=0)
    args = parser.parse_args(argv)
    bundle = load_bundle(args.bundle, robot=args.robot)
    print(report(diagnose(bundle, args.robot, episodes=args.episodes, seed=args.seed)))


if __name__ == "__main__":
    main()
