"""Imitation and continuation warm-up from demonstrations, for every policy kind.

    python -m bicpo_wbc.train.imitation --robot panda --data runs/panda/demos \\
        --policy bicpo --steps 3000 --out runs/panda/bicpo
    python -m bicpo_wbc.train.imitation --robot panda --data runs/panda/corrected \\
        --continue-from runs/panda/bicpo/imitation --steps 4000 --lr 3e-4 --out runs/panda/bicpo-more

BICPO-VLA trains in two stages (the paper's "Training and Deployment"): imitation, L_struct plus
the prior loss on pairs whose targets start at the handoff cycle r + k, with the handoff features
held at zero; then continuation warm-up, the same loss with the rolled handoff features active and
k drawn from {3, 4, 5}. The imitation-only bundle is kept beside the final one ("without its
continuation stage"). The hosts (flow matching, Legato, training-time RTC) train once on
request-aligned pairs, each with the visual selector and its grounding loss (`make_policy`); RTC
is the flow-matching host with inference-time guidance and needs no training of its own.
`continue_training` trains a BICPO-VLA bundle further, in either stage, on new episodes (a new
round of corrections), with the bundle's own input normalization.
"""

from __future__ import annotations

import argparse
import dataclasses
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

import robots
from bicpo_wbc.cli import fraction, non_negative_int, positive_float, positive_int
from bicpo_wbc.data import load_dataset
from bicpo_wbc.runtime.bundle import load_bundle, save_bundle
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from bicpo_wbc.sim import all_tasks, make_scene
from bicpo_wbc.sim.observations import MAX_OBJECTS, TOKEN_DIM
from bicpo_wbc.train.batches import (
    Pairs,
    build_pairs,
    dataset_normalizer,
    with_handoff_normalized,
)
from policies.bicpo_vla import BicpoConfig, BicpoVLA
from policies.encoders import WordTokenizer
from policies.flow_matching import FlowMatchingConfig, FlowMatchingPolicy
from policies.legato import LegatoConfig, LegatoPolicy
from policies.training_rtc import TrainingRTCConfig, TrainingRTCPolicy
from policies.trainer import Trainer, TrainerConfig

#: Euler steps at inference of the BICPO-VLA policies trained here (BicpoConfig.sampling_steps):
#: two, not the paper's one (docs/NOTES.md, "Two Euler steps").
SAMPLING_STEPS = 2
#: The host policy kinds `make_policy` builds ("rtc" builds its flow-matching host).
HOST_KINDS = ("flow-matching", "rtc", "legato", "training-rtc")
#: Stages a bundle can be continued in (`continue_training`).
CONTINUED_STAGES = ("imitation", "warmup")
#: What a warm-up or a continued stage may update (`train`, `continue_training`; `trained_parameters`).
TRAINED_SCOPES = ("all", "continuation", "handoff")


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
    """A fresh policy of `kind` (HOST_KINDS or "bicpo") sized for the robot's action layout.

    The hosts read the instruction through the visual selector and train its grounding loss
    (FlowMatchingConfig.visual_selector, lambda_ground); Legato and training-time RTC train on
    delays up to the layout's largest (Legato: one more). `variant` overrides fields of the
    kind's config: BicpoConfig for "bicpo" (the ablation switches, e.g. {"use_haar": False}),
    FlowMatchingConfig for a host (e.g. {"visual_selector": False}).

    Raises:
        ValueError: an unknown kind, or a variant field its config does not have.
    """
    from controllers.task_space import task_space_layout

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
            sampling_steps=SAMPLING_STEPS,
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
        visual_selector=True,
    )
    if kind not in HOST_KINDS:
        raise ValueError(f"unknown policy kind {kind!r}; known: bicpo, {', '.join(HOST_KINDS)}")
    try:
        flow = dataclasses.replace(flow, **(variant or {}))
    except TypeError as exc:
        raise ValueError(f"variant {variant}: not FlowMatchingConfig fields ({exc}); a host's variant overrides "
                         "those, only BICPO-VLA has ablation switches") from exc  # fmt: skip
    if kind in ("flow-matching", "rtc"):
        return FlowMatchingPolicy(flow)
    if kind == "legato":
        return LegatoPolicy(LegatoConfig(flow=flow, max_delay=max(layout.delays) + 1))
    return TrainingRTCPolicy(TrainingRTCConfig(**dataclasses.asdict(flow), max_delay=max(layout.delays)))


def compile_networks(policy) -> bool:
    """Compile BICPO-VLA's heaviest networks in place with torch.compile (inductor; C++ kernels on
    the CPU): the flow expert, the Mamba blocks, the visual selector and the instruction router.
    `nn.Module.compile` keeps the modules and their parameters where they are, so the state dict,
    checkpoints and bundles have the same keys as an uncompiled policy's and load into one as
    they are. Compilation happens at the first steps (minutes; a disk cache serves later runs of
    the same code and shapes) and again where a stage trains other parameters or a batch has
    another shape. Returns True; False, with a warning, where torch cannot compile here (a
    small probe fails, e.g. without a C++ compiler), the policy left as it was (eager).

    Raises:
        ValueError: `policy` is not a BicpoVLA.
    """
    if not isinstance(policy, BicpoVLA):
        raise ValueError(f"compile_networks compiles BICPO-VLA's networks, not a {type(policy).__name__}")
    try:
        torch.compile(lambda x: x * 2.0 + 1.0)(torch.ones(2))
    except Exception as exc:  # any failure of dynamo, inductor or the C++ toolchain: train eagerly
        warnings.warn(f"torch.compile is unavailable here ({type(exc).__name__}: {exc}); training eagerly", stacklevel=2)
        return False
    modules = [policy.generator.expert, *policy.history.blocks, policy.history.visual, policy.router]
    for module in modules:
        if module is not None:
            module.compile()
    return True


def demonstration_pairs(
    data: Path, robot: robots.Robot, tokenizer: WordTokenizer, layout: PairLayout, normalizer: Normalizer | None = None
) -> tuple[Pairs, Normalizer]:
    """The training pairs of the demonstrations in `data` and the normalizer they were built
    with: `normalizer` as given, or (None) the dataset's statistics with the pairs' handoff
    statistics (`with_handoff_normalized`). The episodes are not kept: the pairs hold their
    normalized frames.

    Raises:
        ValueError: `data` holds another robot's episodes.
    """
    dataset = load_dataset(data)
    if dataset.robot != robot.spec.name:
        raise ValueError(f"{data}: demonstrations of robot {dataset.robot!r}, not {robot.spec.name!r}")
    if normalizer is not None:
        return build_pairs(dataset, robot, tokenizer, normalizer, layout, n_objects=MAX_OBJECTS), normalizer
    normalizer = dataset_normalizer(dataset, layout.action_space, MAX_OBJECTS)
    return with_handoff_normalized(build_pairs(dataset, robot, tokenizer, normalizer, layout, n_objects=MAX_OBJECTS),
                                   normalizer)  # fmt: skip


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
    warmup_trains: str = "continuation",
    compiled: bool = False,
) -> dict[str, Path]:
    """Train `kind` on the demonstrations in `data`; returns the written bundle folders.

    For BICPO-VLA, `warmup_steps` (default `steps`; 0 skips the stage) and `warmup_lr` (default
    `lr`; its cosine schedule restarts there) set the warm-up stage's budget, `warmup_trains`
    what it updates (TRAINED_SCOPES: "continuation", the default, keeps the semantic pathway
    that identifies the behavior as imitation left it and trains P_psi, W_g and the expert's
    attention, MLPs and head to use the rolled handoff; "handoff" trains P_psi and W_g alone;
    "all" trains every parameter; `trained_parameters`). For every
    kind, `variant` overrides fields of its config (see make_policy), `proprio` picks the
    proprio features (`PairLayout.proprio`), `history_dropout` the share of training pairs seen
    with their history cut to the request's step (`Pairs.sampler`), and a BICPO-VLA imitation
    bundle already in `out/imitation` is continued from instead of trained again. `compiled`
    compiles BICPO-VLA's networks (`compile_networks`; eager where torch cannot compile; the
    hosts always train eagerly). The bundles' normalizer holds the dataset's statistics and the
    pairs' handoff statistics (`with_handoff_normalized`)."""
    if warmup_trains not in TRAINED_SCOPES:
        raise ValueError(f"warmup_trains {warmup_trains!r}: expected one of {', '.join(TRAINED_SCOPES)}")
    torch.manual_seed(seed)
    robot = robots.load_robot(robot_name)
    alignment = "handoff" if kind == "bicpo" else "request"
    layout = PairLayout(alignment=alignment, proprio=proprio)
    tokenizer = suite_tokenizer(robot_name)
    pairs, normalizer = demonstration_pairs(data, robot, tokenizer, layout)
    train_pairs, val_pairs = pairs.split(0.1, seed)
    policy = make_policy(kind, robot, layout, tokenizer, size, variant)
    warmup = steps if warmup_steps is None else warmup_steps
    warmup_stage = _StageFit("warmup", lambda p: p, True, warmup, lr if warmup_lr is None else warmup_lr,
                             warmup_trains)  # fmt: skip
    stages = [_StageFit("imitation", _without_handoff, False, steps, lr)] + ([warmup_stage] if warmup else [])
    if kind != "bicpo":
        stages = [_StageFit("imitation", lambda p: p, True, steps, lr)]
    written = {}
    if kind == "bicpo" and (out / "imitation" / "bundle.json").is_file():
        policy.load_state_dict(load_bundle(out / "imitation", robot=robot_name, kind="bicpo").policy.state_dict())
        written["imitation"] = out / "imitation"
        stages = stages[1:]
    if compiled and kind == "bicpo":
        compile_networks(policy)
    recipe = {"data": str(data), "episodes": int(pairs.frames.start.size), "seed": seed, "batch_size": batch_size,
              "history_dropout": history_dropout, "size": dataclasses.asdict(size), "variant": variant or {}}  # fmt: skip
    for fit in stages:
        bundle_dir = out / ("imitation" if fit.name == "imitation" and kind == "bicpo" else "final")
        written[fit.name] = _fit_stage(policy, train_pairs, val_pairs, fit, out, bundle_dir, robot_name, kind,
                                       tokenizer, normalizer, layout, batch_size=batch_size, seed=seed,
                                       progress=progress, history_dropout=history_dropout, recipe=recipe)  # fmt: skip
    return written



@dataclasses.dataclass(frozen=True)
class _StageFit:
    """One training stage: its name, the view of the pairs it trains on, whether the bundle it
    writes feeds the rolled handoff features, its optimizer steps and peak learning rate, and
    which parameters it trains (a TRAINED_SCOPES entry, `trained_parameters`)."""

    name: str
    view: Callable[[Pairs], Pairs]
    handoff_active: bool
    steps: int
    lr: float
    trains: str = "all"


#: Checkpoints a stage writes over its steps; an interrupted stage resumes from the latest.
STAGE_CHECKPOINTS = 10


def trained_parameters(policy, scope: str) -> list:
    """The parameters a stage of scope `scope` (TRAINED_SCOPES) updates: every one ("all"),
    BicpoVLA.continuation_parameters ("continuation": P_psi, W_g and the expert's attention,
    MLPs and head) or BicpoVLA.handoff_parameters ("handoff": P_psi and W_g alone).

    Raises:
        ValueError: `scope` is not one of TRAINED_SCOPES.
    """
    if scope == "all":
        return list(policy.parameters())
    if scope == "continuation":
        return policy.continuation_parameters()
    if scope == "handoff":
        return policy.handoff_parameters()
    raise ValueError(f"trained scope {scope!r}: expected one of {', '.join(TRAINED_SCOPES)}")


def latest_checkpoint(directory: Path) -> Path | None:
    """The trainer checkpoint `step_XXXXXXX/` with the most steps in `directory`, or None."""
    found = sorted(p for p in directory.glob("step_*") if (p / "trainer.json").is_file())
    return found[-1] if found else None


def _fit_stage(
    policy, train_pairs: Pairs, val_pairs: Pairs, fit: _StageFit, out: Path, bundle_dir: Path, robot_name: str,
    kind: str, tokenizer: WordTokenizer, normalizer: Normalizer, layout: PairLayout, *, batch_size: int, seed: int,
    progress: bool, history_dropout: float, recipe: dict,
) -> Path:  # fmt: skip
    """Train `policy` for one stage (trainer state in `out/trainer-<name>`, resumed from its
    latest checkpoint when one is there); returns the bundle written to `bundle_dir`, whose
    recipe is `recipe` with this stage's name, steps, learning rate and trained scope added
    (after the stages before it, `recipe["stages"]`)."""
    trainer_dir = out / f"trainer-{fit.name}"
    config = TrainerConfig(
        steps=fit.steps,
        lr=fit.lr,
        batch_size=batch_size,
        seed=seed,
        out_dir=str(trainer_dir),
        log_every=max(1, fit.steps // 20),
        val_every=max(1, fit.steps // 5),
        checkpoint_every=max(1, fit.steps // STAGE_CHECKPOINTS),
        progress=progress,
    )
    train_batches = fit.view(train_pairs).sampler(history_dropout)
    trainable = trained_parameters(policy, fit.trains)
    kept = {id(p) for p in trainable}
    flags = [(p, p.requires_grad) for p in policy.parameters()]
    for p, _ in flags:
        p.requires_grad_(id(p) in kept)
    try:
        Trainer(policy, train_batches, fit.view(val_pairs).batches(batch_size), config,
                resume_from=latest_checkpoint(trainer_dir)).fit()  # fmt: skip
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)
    stage = {"stage": fit.name, "steps": fit.steps, "lr": fit.lr, "trains": fit.trains}
    recipe["stages"] = [*recipe.get("stages", []), stage]
    return save_bundle(bundle_dir, robot=robot_name, kind=kind, policy=policy, tokenizer=tokenizer,
                       normalizer=normalizer, layout=layout, handoff_active=fit.handoff_active,
                       recipe=dict(recipe))  # fmt: skip



def continue_training(
    source: Path,
    robot_name: str,
    data: Path,
    out: Path,
    *,
    stage: str,
    steps: int,
    lr: float,
    seed: int = 0,
    batch_size: int = 64,
    progress: bool = True,
    history_dropout: float = 0.0,
    trains: str = "all",
    compiled: bool = False,
) -> Path:
    """Train the bundle at `source` further on the episodes in `data` (for instance the
    demonstrations plus a new round of corrections, or the same data at a larger budget);
    returns the bundle written. BICPO-VLA: to `out/imitation` (stage "imitation": handoff
    features held at zero, as in imitation) or `out/final` (stage "warmup": the continuation
    warm-up, handoff features active, which the bundle then feeds). A host (flow matching,
    Legato, training-time RTC): its one stage, "imitation" of every parameter, as `train` fits
    it, to `out/final`. The learning rate follows a fresh cosine schedule peaking at `lr`.
    `trains` "continuation" updates only BicpoVLA.continuation_parameters (P_psi, W_g and the
    expert's attention, MLPs and head, as DPO does), the semantic pathway that identifies the
    behavior frozen; "handoff" only P_psi and W_g; "all" every parameter. `compiled` compiles the networks
    (`compile_networks`).

    The source's tokenizer, layout and normalizer are kept, its handoff statistics included, so
    the continued policy reads its inputs exactly as the source did; `data`'s own statistics
    are not fitted.

    Raises:
        ValueError: `stage` is not one of CONTINUED_STAGES, `trains` not one of TRAINED_SCOPES,
            the source is an RTC bundle (no weights of its own) or a host asked for another
            stage or scope, or `data` holds another robot's episodes.
    """
    if stage not in CONTINUED_STAGES:
        raise ValueError(f"stage {stage!r}: expected one of {', '.join(CONTINUED_STAGES)}")
    if trains not in TRAINED_SCOPES:
        raise ValueError(f"trains {trains!r}: expected one of {', '.join(TRAINED_SCOPES)}")
    bundle = load_bundle(source, robot=robot_name)
    host = bundle.kind != "bicpo"
    if bundle.kind == "rtc":
        raise ValueError(f"{source}: an RTC bundle holds no weights of its own; continue its flow-matching host")
    if host and (stage != "imitation" or trains != "all"):
        raise ValueError(f"{source}: a {bundle.kind!r} host has one stage, imitation of every parameter "
                         f"(got stage {stage!r}, trains {trains!r})")  # fmt: skip
    if bundle.normalizer.handoff_mean is None:
        raise ValueError(f"{source}: its normalizer has no handoff statistics to keep")
    torch.manual_seed(seed)
    if compiled:
        compile_networks(bundle.policy)
    pairs, _ = demonstration_pairs(data, robots.load_robot(robot_name), bundle.tokenizer, bundle.layout,
                                   bundle.normalizer)  # fmt: skip
    train_pairs, val_pairs = pairs.split(0.1, seed)
    imitation = stage == "imitation" and not host  # a host's one stage sees the pairs whole, as `train` fits it
    fit = _StageFit(stage, _without_handoff if imitation else (lambda p: p), not imitation, steps, lr, trains)
    bundle_dir = out / ("imitation" if imitation else "final")
    recipe = {"continued_from": str(source), "source_recipe": bundle.recipe, "source_commit": bundle.commit,
              "data": str(data), "episodes": int(pairs.frames.start.size), "seed": seed, "batch_size": batch_size,
              "history_dropout": history_dropout}  # fmt: skip
    return _fit_stage(bundle.policy, train_pairs, val_pairs, fit, out, bundle_dir, robot_name, bundle.kind,
                      bundle.tokenizer, bundle.normalizer, bundle.layout, batch_size=batch_size, seed=seed,
                      progress=progress, history_dropout=history_dropout, recipe=recipe)  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Imitation and continuation warm-up from demonstrations.")
    parser.add_argument("--robot", required=True, choices=robots.available_robots())
    parser.add_argument("--data", required=True, type=Path, help="demonstration dataset folder")
    parser.add_argument("--policy", choices=["bicpo", "flow-matching", "legato", "training-rtc"],
                        help="policy kind to train from scratch (or --continue-from)")
    parser.add_argument("--continue-from", type=Path, metavar="BUNDLE",
                        help="a bundle to train further on --data (one --stage; a host: imitation)")
    parser.add_argument("--stage", choices=CONTINUED_STAGES, default="imitation",
                        help="the stage --continue-from trains (default imitation)")
    parser.add_argument("--steps", type=positive_int, default=3000, help="optimizer steps per stage")
    parser.add_argument("--lr", type=positive_float, default=3e-4, help="peak learning rate")
    parser.add_argument("--history-dropout", type=fraction, default=0.0)
    parser.add_argument("--trains", choices=TRAINED_SCOPES, default="all",
                        help="with --continue-from: every parameter, or only the continuation pathway")
    parser.add_argument("--batch-size", type=positive_int, default=64)
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--compile", action="store_true",
                        help="compile BICPO-VLA's networks with torch.compile (minutes at the start; "
                             "docs/BENCHMARKS.md gives the break-even)")
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args(argv)
    if (args.policy is None) == (args.continue_from is None):
        parser.error("give exactly one of --policy and --continue-from")
    if args.compile and args.policy not in (None, "bicpo"):
        parser.error("--compile compiles BICPO-VLA's networks; the hosts train eagerly")
    kwargs = {"steps": args.steps, "lr": args.lr, "seed": args.seed, "batch_size": args.batch_size,
              "history_dropout": args.history_dropout, "compiled": args.compile}  # fmt: skip
    if args.continue_from is not None:
        written = {args.stage: continue_training(args.continue_from, args.robot, args.data, args.out,
                                                 stage=args.stage, trains=args.trains, **kwargs)}  # fmt: skip
    else:
        written = train(args.policy, args.robot, args.data, args.out, **kwargs)
    for stage, path in written.items():
        print(f"{stage}: {path}")


if __name__ == "__main__":
    main()
