"""Imitation and continuation warm-up from demonstrations, for every policy kind.

    python -m bicpo_wbc.train.imitation --robot panda --data runs/panda/demos \\
        --policy bicpo --steps 3000 --out runs/panda/bicpo

BICPO-VLA trains in two stages (the paper's "Training and Deployment"): imitation, L_struct plus
the prior loss on pairs whose targets start at the handoff cycle r + k, with the handoff features
held at zero; then continuation warm-up, the same loss with the rolled handoff features active and
k drawn from {3, 4, 5}. The imitation-only bundle is kept beside the final one ("without its
continuation stage"). The hosts (flow matching, Legato) train once on request-aligned pairs; RTC
is the flow-matching host with inference-time guidance and needs no training of its own.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

import robots
from bicpo_wbc.data import load_dataset
from bicpo_wbc.sim import all_tasks, make_scene
from bicpo_wbc.sim.observations import MAX_OBJECTS, TOKEN_DIM
from bicpo_wbc.train.batches import Normalizer, PairLayout, Pairs, build_pairs, with_handoff_normalized
from bicpo_wbc.train.bundle import load_bundle, save_bundle
from policies.bicpo_vla import BicpoConfig, BicpoVLA
from policies.encoders import WordTokenizer
from policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from policies.legato import LegatoConfig, LegatoPolicy
from policies.trainer import Trainer, TrainerConfig


@dataclasses.dataclass(frozen=True)
class ModelSize:
    """Network sizes for CPU training (the defaults train in minutes on two cores)."""

    d_model: int = 96
    heads: int = 4
    layers: int = 2


def suite_tokenizer(robot_name: str) -> WordTokenizer:
    """A word tokenizer over every instruction the robot's suite can issue."""
    scene = make_scene(robot_name)
    return WordTokenizer.from_texts([task.instruction for task in all_tasks(scene)])


def make_policy(
    kind: str,
    robot: robots.Robot,
    layout: PairLayout,
    tokenizer: WordTokenizer,
    size: ModelSize,
    variant: dict | None = None,
):
    """A fresh policy of `kind` sized for the robot's action layout; `variant` overrides
    BicpoConfig fields (the ablation switches, e.g. {"use_haar": False}), BICPO-VLA only."""
    if variant and kind != "bicpo":
        raise ValueError(f"variant {variant} given for a {kind!r} policy; only BICPO-VLA has ablation switches")
    from controllers.ik import task_space_layout

    d_a = task_space_layout(robot.spec).dim if layout.action_space == "task" else robot.spec.n
    n = robot.spec.n
    if kind == "bicpo":
        config = BicpoConfig(
            d_model=size.d_model,
            n_heads=size.heads,
            horizon=layout.horizon,
            action_dim=d_a,
            n_channels=n,
            d_v=TOKEN_DIM,
            d_p=layout.proprio_dim(robot.spec),
            vocab_size=tokenizer.vocab_size,
            history=layout.history,
            expert_layers=size.layers,
        )
        try:
            config = dataclasses.replace(config, **(variant or {}))
        except TypeError as exc:
            raise ValueError(f"variant {variant}: not BicpoConfig fields ({exc})") from exc
        return BicpoVLA(config)
    flow = FlowMatchingConfig(
        d_a=d_a,
        d_v=TOKEN_DIM,
        d_p=layout.proprio_dim(robot.spec),
        n=n,
        vocab_size=tokenizer.vocab_size,
        H=layout.horizon,
        history=layout.history,
        max_instruction=layout.max_instruction,
        d_model=size.d_model,
        heads=size.heads,
        layers=size.layers,
    )
    if kind in ("flow-matching", "rtc"):
        return FlowMatchingPolicy(flow)
    if kind == "legato":
        return LegatoPolicy(LegatoConfig(flow=flow, max_delay=max(layout.delays) + 1))
    raise ValueError(f"unknown policy kind {kind!r}; known: bicpo, flow-matching, rtc, legato")


def _without_handoff(pairs: Pairs) -> Pairs:
    return dataclasses.replace(pairs, handoff=pairs.handoff * 0.0)


def train(
    kind: str,
    robot_name: str,
    data: Path,
    out: Path,
    *,
    steps: int,
    seed: int = 0,
    batch_size: int = 64,
    lr: float = 3e-4,
    size: ModelSize = ModelSize(),
    progress: bool = True,
    warmup_steps: int | None = None,
    warmup_lr: float | None = None,
    variant: dict | None = None,
    proprio: str = "position_velocity",
    history_dropout: float = 0.0,
) -> dict[str, Path]:
    """Train `kind` on the demonstrations in `data`; returns the written bundle folders.

    For BICPO-VLA, `warmup_steps` (default `steps`; 0 skips the stage) and `warmup_lr` (default
    `lr`; its cosine schedule restarts there) set the warm-up stage's budget, `variant`
    overrides BicpoConfig fields (see make_policy), `proprio` picks the proprio features
    (`PairLayout.proprio`), `history_dropout` the share of training pairs seen with their
    history cut to the request's step (`Pairs.sampler`), and an imitation bundle already in
    `out/imitation` is continued from instead of trained again. The bundles' normalizer holds
    the dataset's statistics and the pairs' handoff statistics (`with_handoff_normalized`)."""
    torch.manual_seed(seed)
    robot = robots.load_robot(robot_name)
    dataset = load_dataset(data)
    if dataset.robot != robot_name:
        raise ValueError(f"{data}: demonstrations of robot {dataset.robot!r}, not {robot_name!r}")
    alignment = "handoff" if kind == "bicpo" else "request"
    layout = PairLayout(alignment=alignment, proprio=proprio)
    tokenizer = suite_tokenizer(robot_name)
    normalizer = Normalizer.from_dataset(dataset, layout.action_space, MAX_OBJECTS)
    pairs, normalizer = with_handoff_normalized(
        build_pairs(dataset, robot, tokenizer, normalizer, layout, n_objects=MAX_OBJECTS), normalizer
    )
    train_pairs, val_pairs = pairs.split(0.1, seed)
    policy = make_policy(kind, robot, layout, tokenizer, size, variant)
    warmup = steps if warmup_steps is None else warmup_steps
    warmup_stage = ("warmup", lambda p: p, True, warmup, lr if warmup_lr is None else warmup_lr)
    stages = [("imitation", _without_handoff, False, steps, lr)] + ([warmup_stage] if warmup else [])
    if kind != "bicpo":
        stages = [("imitation", lambda p: p, True, steps, lr)]
    written = {}
    if kind == "bicpo" and (out / "imitation" / "bundle.json").is_file():
        policy.load_state_dict(load_bundle(out / "imitation", robot=robot_name, kind="bicpo").policy.state_dict())
        written["imitation"] = out / "imitation"
        stages = stages[1:]
    for name, view, handoff_active, stage_steps, stage_lr in stages:
        config = TrainerConfig(
            steps=stage_steps,
            lr=stage_lr,
            batch_size=batch_size,
            seed=seed,
            out_dir=str(out / f"trainer-{name}"),
            log_every=max(1, stage_steps // 20),
            val_every=max(1, stage_steps // 5),
            checkpoint_every=stage_steps,
            progress=progress,
        )
        Trainer(policy, view(train_pairs).sampler(history_dropout), view(val_pairs).batches(batch_size), config).fit()
        bundle_dir = out / ("imitation" if name == "imitation" and kind == "bicpo" else "final")
        written[name] = save_bundle(
            bundle_dir,
            robot=robot_name,
            kind=kind,
            policy=policy,
            tokenizer=tokenizer,
            normalizer=normalizer,
            layout=layout,
            handoff_active=handoff_active,
        )
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description="Imitation and continuation warm-up from demonstrations.")
    parser.add_argument("--robot", required=True, choices=robots.available_robots())
    parser.add_argument("--data", required=True, type=Path, help="demonstration dataset folder")
    parser.add_argument("--policy", required=True, choices=["bicpo", "flow-matching", "legato"])
    parser.add_argument("--steps", type=int, default=3000, help="optimizer steps per stage")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args()
    written = train(args.policy, args.robot, args.data, args.out, steps=args.steps, seed=args.seed,
                    batch_size=args.batch_size)
    for stage, path in written.items():
        print(f"{stage}: {path}")


if __name__ == "__main__":
    main()
