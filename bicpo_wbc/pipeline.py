"""From nothing to the shipped policies, with the project's own commands.

    python -m bicpo_wbc.pipeline --robot panda --out runs/panda

1. demonstrations: scripted experts in the task suite, through the executor (delay k = 4),
   in worker processes (`bicpo_wbc.data.generate_episodes`); failed episodes are dropped;
2. correction episodes, in rounds: a BICPO-VLA imitation policy trained on the data so far
   drives, the expert takes over and finishes (`bicpo_wbc.corrections`), added to the
   demonstrations; on them, imitation and
   continuation warm-up of BICPO-VLA and imitation of the hosts (flow matching, Legato,
   training-time RTC; `bicpo_wbc.train.imitation`), each with the same visual selector and
   grounding loss and the same optimizer steps as BICPO-VLA; RTC is the flow-matching host with
   inference-time guidance;
3. preference stages, one per reference policy (BICPO-VLA after its warm-up, flow matching, RTC,
   Legato, training-time RTC): requests recorded by running the reference in the executor, same-condition
   candidates ranked by J_cont (`bicpo_wbc.train.candidates`), then reference-relative Flow-DPO
   and, on the same pairs with the same budget, the chosen-only SFT baseline
   (`bicpo_wbc.train.dpo`); requests and pairs are kept under `OUT/preference/`;
4. ablations (table 4 of `bicpo_wbc.evaluate`): BICPO-VLA variants without Haar coordinates,
   without instruction routing, and with the instruction at query or memory fusion, each trained
   (on the corrected data) and preference-optimized like the full model at the ablation budget,
   beside a full model of that budget and its warm-up ("without BICPO").

The result is one folder of bundles: bicpo (after DPO), bicpo-sft, bicpo-warmup (before DPO),
bicpo-imitation (without the continuation stage), flow-matching, rtc, legato, training-rtc, each
host's -dpo and -sft, and ablation-*. Each stage is skipped once its output exists, so an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import robots
from bicpo_wbc.cli import (
    fraction,
    non_negative_int,
    positive_float,
    positive_int,
    segments,
)
from bicpo_wbc.corrections import record_corrections
from bicpo_wbc.data import generate_episodes, load_dataset, write_dataset
from bicpo_wbc.episode_store import EpisodeStore
from bicpo_wbc.episodes import DemonstrationJob, record_demonstration
from bicpo_wbc.errors import BicpoError
from bicpo_wbc.runtime.bundle import (
    bundle_digest,
    load_bundle,
    save_derived,
    save_preference_report,
    save_rtc_bundle,
)
from bicpo_wbc.runtime.features import PROPRIO_KINDS
from bicpo_wbc.train.candidates import CandidateConfig
from bicpo_wbc.train.dpo import DPO_SCOPES
from bicpo_wbc.train.imitation import (
    TRAINED_SCOPES,
    ModelSize,
    continue_training,
    train,
)
from policies.rtc import RTCConfig

#: Preference stages: (reference bundle, its continuity-DPO bundle, its chosen-only SFT bundle).
PREFERENCE_STAGES = (
    ("bicpo-warmup", "bicpo", "bicpo-sft"),
    ("flow-matching", "flow-matching-dpo", "flow-matching-sft"),
    ("rtc", "rtc-dpo", "rtc-sft"),
    ("legato", "legato-dpo", "legato-sft"),
    ("training-rtc", "training-rtc-dpo", "training-rtc-sft"),
)

#: The host policies trained by imitation beside BICPO-VLA (RTC is flow matching's guided sampler).
HOSTS = ("flow-matching", "legato", "training-rtc")

#: Table 4's BICPO-VLA variants: name -> BicpoConfig switches (the paper's "Ablation Studies").
ABLATIONS = {
    "full": {},
    "no-haar": {"use_haar": False},
    "no-routing": {"instruction_routing": False},
    "query-fusion": {"instruction_entry": "query_fusion"},
    "memory-fusion": {"instruction_entry": "memory_fusion"},
}


@dataclass(frozen=True)
class Budget:
    """A BICPO-VLA training budget: imitation and warm-up optimizer steps, peak learning rate,
    the warm-up's peak learning rate (None: the same) and the parameters it trains
    (`train.imitation.TRAINED_SCOPES`), the proprio features of its layout
    (`PairLayout.proprio`), its history dropout (`Pairs.sampler`), and `continued`: further
    imitation segments on the same data after the first `steps`, each (steps, peak learning
    rate) on a fresh cosine schedule (`train.imitation.continue_training`), before the
    warm-up."""

    steps: int
    warmup_steps: int
    lr: float
    warmup_lr: float | None = None
    proprio: str = "position_pose"
    history_dropout: float = 0.0
    continued: tuple[tuple[int, float], ...] = ()
    warmup_trains: str = "continuation"


#: The further imitation segments of the main budget and of the hosts, (steps, peak lr) each:
#: 14000 steps at 1e-3, then 8000 and 16000 at 3e-4, 38000 in all (docs/NOTES.md, "A larger
#: budget" and "38000 steps for every policy").
CONTINUED_SEGMENTS = ((8000, 3e-4), (16000, 3e-4))


@dataclass(frozen=True)
class PipelineConfig:
    """Budgets of the pipeline: the rounds and budgets that built the Panda's policies.

    Attributes:
        demonstrations: scripted-expert episodes attempted (failed ones are dropped).
        instructions_per_scene: instructions each demonstrated scene is recorded under: the same
            start with different targets is what makes a policy read the instruction instead of
            the motion its history shows.
        bicpo: the main BICPO-VLA budget.
        hosts: the hosts trained beside BICPO-VLA (HOSTS; flow matching always, RTC guides it).
        host_steps, host_lr: imitation budget of every host (with the main budget's proprio
            features and history dropout); by default BICPO-VLA's own steps and learning rate,
            so that the hosts compete at an equal optimizer budget.
        host_continued: the hosts' further imitation segments, as the main budget's `continued`.
        batch_size, size: shared by every imitation run.
        compiled: compile BICPO-VLA's networks in each of its trainings (round policies, imitation,
            segments, warm-up; `train.imitation.compile_networks`: the same loss curve within
            noise, fewer CPU seconds a step, docs/BENCHMARKS.md); the hosts train eagerly.
        dpo_episodes: full-length episodes whose requests each preference stage records, from
            the episode set "preference" (`bicpo_wbc.evaluate.SEED_SETS`, disjoint from dev
            and test), each a scene of its own.
        dpo_steps, dpo_lr: optimizer steps and AdamW learning rate of every DPO and SFT run.
        preference_stages: the references (of PREFERENCE_STAGES) whose preference stage runs.
        preference_part: episodes a preference stage records (and ranks) per saved part: an
            interrupted stage resumes at its first missing part.
        workers: processes that record demonstrations.
        corrections: correction episodes (`bicpo_wbc.corrections`) per round, added to the
            demonstrations every policy is then trained on; 0 trains them on the demonstrations
            alone.
        max_takeover: one round of corrections per entry, each the last request the round's
            policy may drive before the expert takes over. Round j's policy is a BICPO-VLA
            imitation policy trained on the demonstrations and the corrections of the rounds
            before it; later rounds, driven by better policies, reach the later phases of a
            task (grasp, carry, place) before the expert takes over, so they may drive longer.
        correction_steps: imitation steps of each round's policy (the main budget's learning
            rate, proprio features and history dropout).
        ablations: build table 4's variants, at `ablation` (the budget the variants and their
            own full model share: the main one's first 22000 imitation steps, its warm-up).
        candidates: how preference pairs are drawn and ranked (its seed is replaced by the run's);
            its energy_window (None: the whole chunk; 2: the first two entries from the
            handoff, BICPO-VLA's Haar pair (c_0, d_0)) is also the window every DPO and SFT
            energy is scored on.
        dpo_beta_scale: every preference stage's beta is this over the mean energy of its pairs
            (`bicpo_wbc.train.dpo`, energy normalization).
        dpo_trains: what BICPO-VLA's DPO and SFT update (`bicpo_wbc.train.dpo.DPO_SCOPES`); the
            hosts' stages always train their velocity network.
    """

    demonstrations: int = 720
    instructions_per_scene: int = 3
    bicpo: Budget = Budget(steps=14000, warmup_steps=1500, lr=1e-3, warmup_lr=1e-4, history_dropout=0.3,
                           continued=CONTINUED_SEGMENTS)  # fmt: skip
    hosts: tuple[str, ...] = HOSTS
    host_steps: int = 14000
    host_lr: float = 1e-3
    host_continued: tuple[tuple[int, float], ...] = CONTINUED_SEGMENTS
    batch_size: int = 64
    size: ModelSize = ModelSize()
    compiled: bool = False
    dpo_episodes: int = 220
    dpo_steps: int = 600
    dpo_lr: float = 2e-4
    preference_stages: tuple[str, ...] = tuple(reference for reference, _, _ in PREFERENCE_STAGES)
    preference_part: int = 20
    workers: int = 2
    corrections: int = 720
    max_takeover: tuple[int, ...] = (15, 30, 40)
    correction_steps: int = 3000
    ablations: bool = True
    ablation: Budget = Budget(steps=14000, warmup_steps=1500, lr=1e-3, warmup_lr=1e-4, history_dropout=0.3,
                              continued=CONTINUED_SEGMENTS[:1])  # fmt: skip
    candidates: CandidateConfig = CandidateConfig(candidates=8, pairs_per_request=3, rank_unbounded=True)
    dpo_beta_scale: float = 1.0
    dpo_trains: str = "handoff"


#: Where a robot's budget departs from `PipelineConfig`'s (the Panda's): field -> value. ALOHA's
#: episodes are longer and drive two arms, and its IK checks many more pairs per candidate, so it
#: records fewer demonstrations, corrections per round and preference episodes (a failing episode
#: runs 25 s at a request every 0.16 s, the Panda's 20 s at one every 0.4 s), and runs the
#: preference stages of BICPO-VLA and its flow-matching host only; table 4's ablations are the
#: Panda's alone. Its takeovers reach as far into a task in time as the Panda's (15, 30, 40
#: requests of 0.4 s), so a round's policy drives up to 2.5 times as many requests. Its BICPO-VLA
#: trainings, the longest of the pipeline, run compiled.
ROBOT_BUDGETS: dict[str, dict] = {
    "aloha": {"demonstrations": 480, "corrections": 240, "max_takeover": (38, 75, 100), "ablations": False,
              "dpo_episodes": 40, "preference_stages": ("bicpo-warmup", "flow-matching"), "preference_part": 5,
              "compiled": True},
}  # fmt: skip


def robot_config(robot: str) -> PipelineConfig:
    """The pipeline's default budgets for `robot` (PipelineConfig with ROBOT_BUDGETS applied)."""
    return dataclasses.replace(PipelineConfig(), **ROBOT_BUDGETS.get(robot, {}))


def demonstrations(robot: str, out: Path, count: int, seed: int, workers: int, instructions_per_scene: int = 1) -> Path:
    """Record `count` scripted-expert episodes (successful ones kept) into `out`: count /
    instructions_per_scene scenes, each demonstrated under that many instructions (its own and
    variants drawn by `make_scene_instruction_episode`). Each is kept as it finishes in the
    episode store `<out>-episodes`, so an interrupted recording resumes where it stopped."""
    if instructions_per_scene < 1:
        raise ValueError(f"instructions_per_scene = {instructions_per_scene}, expected >= 1")
    scenes = -(-count // instructions_per_scene)
    jobs = [DemonstrationJob(seed * 1_000_003 + i, v, robot) for i in range(scenes) for v in range(instructions_per_scene)]
    store = EpisodeStore(out.with_name(out.name + "-episodes"))  # an interrupted recording resumes
    episodes = [e for e in generate_episodes(record_demonstration, jobs[:count], workers=workers, store=store) if e.success]
    if not episodes:
        raise RuntimeError(f"no scripted-expert episode of {robot} succeeded")
    fps = 1.0 / robots.robot_spec(robot).control_period
    return write_dataset(out, episodes, robot=robot, fps=fps)


def _done(bundle: Path) -> bool:
    return (bundle / "bundle.json").is_file()


def build_all(robot: str, out: Path, *, seed: int = 0, config: PipelineConfig = PipelineConfig()) -> Path:
    """Run every stage; returns the folder of bundles."""
    out = Path(out)
    bundles = out / "bundles"
    bundles.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    data = out / "demos"
    if not (data / "meta" / "info.json").is_file():
        demonstrations(robot, data, config.demonstrations, seed, config.workers, config.instructions_per_scene)
    print(f"demonstrations: {len(load_dataset(data, with_stats=False).episodes)} episodes ({time.perf_counter() - start:.0f} s)")
    train_data = corrected_demonstrations(robot, data, out, seed=seed, config=config) if config.corrections else data
    if not _done(bundles / "bicpo-warmup"):
        written = bicpo_bundles(robot, train_data, out, seed=seed, config=config)
        shutil.copytree(written["imitation"], bundles / "bicpo-imitation", dirs_exist_ok=True)
        shutil.copytree(written["warmup"], bundles / "bicpo-warmup", dirs_exist_ok=True)
    if "flow-matching" not in config.hosts or not set(config.hosts) <= set(HOSTS):
        raise ValueError(f"hosts {config.hosts}: expected flow-matching and any of {HOSTS}")
    for kind in config.hosts:
        if not _done(bundles / kind):
            shutil.copytree(host_bundle(kind, robot, train_data, out, seed=seed, config=config), bundles / kind,
                            dirs_exist_ok=True)  # fmt: skip
    fm = load_bundle(bundles / "flow-matching", robot=robot)
    save_rtc_bundle(bundles / "rtc", host=bundles / "flow-matching", rtc=RTCConfig(execution_horizon=fm.layout.stride),
                    recipe={"pipeline": _config_json(config), "seed": seed})  # fmt: skip
    print(f"imitation done ({time.perf_counter() - start:.0f} s)")
    preference_stages(robot, bundles, data, out, seed=seed, config=config)
    print(f"preference stages done ({time.perf_counter() - start:.0f} s)")
    if config.ablations:
        ablations(robot, train_data, data, out, bundles, seed=seed, config=config)
        print(f"ablations done ({time.perf_counter() - start:.0f} s)")
    return bundles


def preference_stages(robot: str, bundles: Path, data: Path, out: Path, *, seed: int, config: PipelineConfig) -> None:
    """The preference stage (`preference_stage`) of each reference in `config.preference_stages`
    whose bundle is in `bundles` and whose DPO and SFT bundles are not yet (PREFERENCE_STAGES
    names them), with its work folder in `out/preference/<reference>`.

    Raises:
        ValueError: `config.preference_stages` names a reference PREFERENCE_STAGES does not."""
    known = [reference for reference, _, _ in PREFERENCE_STAGES]
    unknown = sorted(set(config.preference_stages) - set(known))
    if unknown:
        raise ValueError(f"preference_stages {unknown}: expected any of {known}")
    for reference, dpo, sft in PREFERENCE_STAGES:
        if reference not in config.preference_stages:
            continue
        if _done(bundles / reference) and not (_done(bundles / dpo) and _done(bundles / sft)):
            preference_stage(robot, bundles / reference, data, out / "preference" / reference, bundles / dpo,
                             bundles / sft, seed=seed, config=config)  # fmt: skip


def bicpo_bundles(robot: str, data: Path, out: Path, *, seed: int, config: PipelineConfig,
                  budget: Budget | None = None, variant: dict | None = None) -> dict[str, Path]:  # fmt: skip
    """BICPO-VLA's imitation and warm-up bundles at `budget` (None: `config.bicpo`) on `data`,
    of the architecture `variant` (ABLATIONS' switches; None: the full model): imitation in
    `out/bicpo`, its continued segments in `out/bicpo-continued-<j>` (j from 1) and the warm-up
    from the last of them, in `out/bicpo-warmup` (every part resumes, and a finished one is not
    trained again). Returns {"imitation": folder, "warmup": folder}."""
    budget = config.bicpo if budget is None else budget
    common = dict(seed=seed, batch_size=config.batch_size, history_dropout=budget.history_dropout)
    warmup_lr = budget.lr if budget.warmup_lr is None else budget.warmup_lr
    imitation = out / "bicpo" / "imitation"
    if not _done(imitation):
        train("bicpo", robot, data, out / "bicpo", steps=budget.steps, warmup_steps=0, lr=budget.lr,
              proprio=budget.proprio, size=config.size, variant=variant, compiled=config.compiled,
              **common)  # fmt: skip
    imitation = _continued(imitation, "bicpo", budget.continued, robot, data, out, common, compiled=config.compiled)
    warmup = out / "bicpo-warmup" / "final"
    if not _done(warmup):
        continue_training(imitation, robot, data, out / "bicpo-warmup", stage="warmup", steps=budget.warmup_steps,
                          lr=warmup_lr, trains=budget.warmup_trains, compiled=config.compiled, **common)  # fmt: skip
    return {"imitation": imitation, "warmup": warmup}


def host_bundle(kind: str, robot: str, data: Path, out: Path, *, seed: int, config: PipelineConfig) -> Path:
    """A host's imitation bundle at `config.host_steps` on `data` (in `out/<kind>`), then its
    `host_continued` segments (in `out/<kind>-continued-<j>`, j from 1), with the main budget's
    proprio features and history dropout; a finished part is not trained again. Returns the
    last folder."""
    common = dict(seed=seed, batch_size=config.batch_size, history_dropout=config.bicpo.history_dropout)
    host = out / kind / "final"
    if not _done(host):
        train(kind, robot, data, out / kind, steps=config.host_steps, lr=config.host_lr, proprio=config.bicpo.proprio,
              size=config.size, **common)  # fmt: skip
    return _continued(host, kind, config.host_continued, robot, data, out, common)


def _continued(source: Path, kind: str, segments: tuple[tuple[int, float], ...], robot: str, data: Path, out: Path,
               common: dict, compiled: bool = False) -> Path:  # fmt: skip
    """`source` trained on by imitation through `segments` ((steps, peak lr) each), segment j
    in `out/<kind>-continued-<j>` (BICPO-VLA's networks compiled where `compiled`); a finished
    segment is not trained again. Returns the last bundle (`source` without segments)."""
    for j, (steps, lr) in enumerate(segments, start=1):
        folder = out / f"{kind}-continued-{j}"
        bundle = folder / ("imitation" if kind == "bicpo" else "final")
        if not _done(bundle):
            continue_training(source, robot, data, folder, stage="imitation", steps=steps, lr=lr, compiled=compiled,
                              **common)  # fmt: skip
        source = bundle
    return source


def corrected_demonstrations(robot: str, data: Path, out: Path, *, seed: int, config: PipelineConfig) -> Path:
    """The demonstrations plus `config.corrections` correction episodes per round of
    `config.max_takeover`, in `out/corrected-<last round>`.

    Round j's episodes are driven by a BICPO-VLA imitation policy (`out/bicpo-round-j`) trained on
    `out/corrected-<j-1>` (the demonstrations for j = 1), each round in scenes of its own;
    `out/corrected-j` holds everything up to round j. A finished round is not recorded again, and
    an interrupted one resumes from the episodes it kept (`out/bicpo-round-j/correction-episodes`)."""
    if not config.max_takeover:
        raise ValueError("PipelineConfig.max_takeover is empty: no round of corrections to record")
    budget, train_data = config.bicpo, data
    demos = load_dataset(data, with_stats=False)
    for j, max_takeover in enumerate(config.max_takeover, start=1):
        corrected = out / f"corrected-{j}"
        if not (corrected / "meta" / "info.json").is_file():
            policy = out / f"bicpo-round-{j}"
            if not _done(policy / "imitation"):
                train("bicpo", robot, train_data, policy, steps=config.correction_steps, warmup_steps=0, lr=budget.lr,
                      proprio=budget.proprio, history_dropout=budget.history_dropout, seed=seed,
                      batch_size=config.batch_size, size=config.size, compiled=config.compiled)  # fmt: skip
            episodes = record_corrections(policy / "imitation", config.corrections, seed=seed, max_takeover=max_takeover,
                                          workers=config.workers, suite=robot, first=(j - 1) * config.corrections,
                                          store=EpisodeStore(policy / "correction-episodes"))  # fmt: skip
            print(f"corrections, round {j}: {len(episodes)} of {config.corrections} episodes finished by the expert")
            earlier = load_dataset(train_data, with_stats=False).episodes
            write_dataset(corrected, list(earlier) + episodes, robot=robot, fps=demos.info["fps"])
        train_data = corrected
    return train_data


def preference_stage(
    robot: str, reference: Path, data: Path, work: Path, dpo_out: Path, sft_out: Path | None, *, seed: int,
    config: PipelineConfig,
) -> dict:  # fmt: skip
    """Continuation preference optimization of one reference bundle: record its requests, build
    same-condition preference pairs (both kept in `work`), then Flow-DPO into `dpo_out` and, from
    a fresh copy of the reference on the same pairs, replay and budget, chosen-only SFT into
    `sft_out` (None: no SFT). A report (request and pair counts, what the ranking dropped, beta
    and lambda_+) goes into each bundle as preference.json, and the recipe (the pipeline config,
    the reference, the replay data) into its bundle.json; with no pair there is nothing to
    learn, no bundle is written and `dpo_out` holds the report alone. Returns the report."""
    from bicpo_wbc.sim.observations import MAX_OBJECTS
    from bicpo_wbc.train.batches import build_pairs
    from bicpo_wbc.train.dpo import DPOConfig, support_weight, train_dpo, train_sft

    bundle = load_bundle(reference, robot=robot)
    requests, pairs = preference_data(reference, robot, work, episodes=config.dpo_episodes, seed=seed,
                                      candidates=config.candidates, workers=config.workers,
                                      part=config.preference_part)  # fmt: skip
    report = {"reference": reference.name, "requests": len(requests), "pairs": len(pairs),
              "episodes": len(np.unique(requests.episode)), "ranking": pairs.meta}  # fmt: skip
    if len(pairs) == 0:
        save_preference_report(dpo_out, report)
        print(f"{reference.name}: no preference pair from {len(requests)} requests (see {dpo_out}/preference.json): "
              "every candidate was invalid or within the margin; no DPO or SFT bundle written")  # fmt: skip
        return report
    replay = build_pairs(load_dataset(data), robots.load_robot(robot), bundle.tokenizer, bundle.normalizer,
                         bundle.layout, n_objects=MAX_OBJECTS)  # fmt: skip
    energy = float(np.mean(np.concatenate([pairs.preferred_energy, pairs.rejected_energy])))
    beta = config.dpo_beta_scale / max(energy, 1e-6)  # energies at the sampler's own flow times
    trains = config.dpo_trains if bundle.kind == "bicpo" else "continuation"  # a host's one scope
    dpo = DPOConfig(steps=config.dpo_steps, lr=config.dpo_lr, seed=seed, beta=beta, progress=False, trains=trains,
                    handoff_window=config.candidates.energy_window)  # the window the pairs' energies were scored on
    report.update(beta=beta, lambda_plus=support_weight(pairs.confidence, beta), energy_taus=pairs.meta["energy_taus"],
                  energy_window=pairs.meta.get("energy_window"))  # fmt: skip
    recipe = {"pipeline": _config_json(config), "seed": seed, "reference": str(reference),
              "reference_commit": bundle.commit, "replay": str(data), "preference_data": str(work)}  # fmt: skip
    save_derived(dpo_out, bundle, train_dpo(bundle.policy, pairs, requests, replay, dpo), recipe=recipe, report=report)
    if sft_out is not None:
        fresh = load_bundle(reference, robot=robot)
        save_derived(sft_out, fresh, train_sft(fresh.policy, pairs, requests, replay, dpo),
                     recipe={**recipe, "objective": "chosen-only SFT"}, report=report)  # fmt: skip
    return report


def _config_json(config: PipelineConfig) -> dict:
    """The pipeline config as plain JSON (dataclasses as dicts, tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


@dataclass(frozen=True)
class _PreferencePart:
    """One part of a preference data set: `count` episodes from `first`, into `folder`."""

    reference: Path
    robot: str
    folder: Path
    first: int
    count: int
    seed: int
    candidates: CandidateConfig


def _record_part(part: _PreferencePart) -> Path:
    """Record a part's requests, rank their candidates, write both into part.folder (module
    level, so that worker processes can run it)."""
    from bicpo_wbc.evaluate import POLICY_SECONDS, seed_set
    from bicpo_wbc.runtime.source import policy_ik_config
    from bicpo_wbc.train.candidates import build_preference_pairs
    from bicpo_wbc.train.requests import record_requests
    from controllers.ik import ChunkIK

    bundle = load_bundle(part.reference, robot=part.robot)
    ik = ChunkIK(robots.load_robot(part.robot), policy_ik_config(part.robot))
    requests = record_requests(bundle, episodes=part.count, max_seconds=POLICY_SECONDS[part.robot],
                               seed=seed_set("preference") + part.seed, first=part.first)  # fmt: skip
    noise = int(np.random.SeedSequence([part.seed, part.first]).generate_state(1)[0])
    pairs = build_preference_pairs(bundle.policy, requests, ik, bundle.normalizer,
                                   dataclasses.replace(part.candidates, seed=noise))  # fmt: skip
    requests.save(part.folder / "requests")
    pairs.save(part.folder / "pairs")
    return part.folder


class PreferenceDataError(BicpoError):
    """A preference work folder holds parts recorded under another reference or settings."""


#: The file in a preference work folder that names what its parts were recorded from.
PROVENANCE_FILE = "provenance.json"


def _claim_work_folder(work: Path, provenance: dict) -> None:
    """Record `provenance` in `work` (PROVENANCE_FILE), or check it against the one recorded
    there, so that a stage resumes only on parts from the same reference bundle, robot, seed and
    candidate settings. Raises PreferenceDataError for parts recorded otherwise or of unknown
    origin; it removes nothing."""
    file, provenance = work / PROVENANCE_FILE, json.loads(json.dumps(provenance))
    if file.is_file():
        recorded = json.loads(file.read_text())
        if recorded != provenance:
            changed = sorted(k for k in provenance.keys() | recorded.keys() if recorded.get(k) != provenance.get(k))
            raise PreferenceDataError(f"{work}: its parts were recorded with another {', '.join(changed)} "
                                      f"({file}); move the folder away to record afresh")  # fmt: skip
        return
    if work.is_dir() and any(work.glob("part-*")):
        raise PreferenceDataError(f"{work}: parts of unknown origin (no {PROVENANCE_FILE}); move the folder away")
    work.mkdir(parents=True, exist_ok=True)
    file.write_text(json.dumps(provenance, indent=2) + "\n")


def preference_data(
    reference: Path, robot: str, work: Path, *, episodes: int, seed: int, candidates: CandidateConfig, workers: int = 1,
    part: int = 20,
):  # fmt: skip
    """The requests and same-condition preference pairs of the reference bundle at `reference`,
    recorded in parts of `part` episodes under `work/part-XXXX/` (requests and pairs
    each; missing parts in `workers` processes, torch on one thread each), so that an
    interrupted stage resumes at its missing parts; returns their concatenation in order
    (`join_parts`), the same for any `workers`. The folder records the reference's
    `bundle_digest`, the robot, seed, part size, candidate settings and the IK configuration that
    maps the candidates (`policy_ik_config`) (PROVENANCE_FILE): resuming under any other raises
    PreferenceDataError.

    Episode e is the full-length run of the evaluation's episode e of the set "preference"
    plus `seed` (`record_requests`, `bicpo_wbc.evaluate.SEED_SETS`); the candidate noise of the
    part starting at episode e is seeded (seed, e).
    """
    from bicpo_wbc.evaluate import single_threaded, worker_context
    from bicpo_wbc.runtime.source import policy_ik_config
    from bicpo_wbc.train.candidates import PreferencePairs, join_parts
    from bicpo_wbc.train.requests import RequestBuffer

    if part < 1:
        raise ValueError(f"part = {part}: expected >= 1 episodes per part")
    _claim_work_folder(work, {"robot": robot, "seed": seed, "part": part, "candidates": dataclasses.asdict(candidates),
                              "reference": bundle_digest(reference),
                              "ik": dataclasses.asdict(policy_ik_config(robot))})  # fmt: skip
    folders = [work / f"part-{first:04d}" for first in range(0, episodes, part)]
    missing = [
        _PreferencePart(reference, robot, folder, first, min(part, episodes - first), seed, candidates)
        for folder, first in zip(folders, range(0, episodes, part))
        if not (folder / "pairs" / "meta.json").is_file()
    ]  # fmt: skip
    if workers > 1 and len(missing) > 1:
        with ProcessPoolExecutor(min(workers, len(missing)), mp_context=worker_context(),
                                 initializer=single_threaded) as pool:  # fmt: skip
            list(pool.map(_record_part, missing))
    else:
        for part in missing:
            _record_part(part)
    return join_parts([(RequestBuffer.load(f / "requests"), PreferencePairs.load(f / "pairs")) for f in folders])


def ablations(robot: str, data: Path, replay: Path, out: Path, bundles: Path, *, seed: int,
              config: PipelineConfig) -> None:  # fmt: skip
    """Table 4's bundles: every ABLATIONS variant trained on `data` as BICPO-VLA is
    (`bicpo_bundles` at `config.ablation`, in `out/ablations/<name>`) and optimized by its own
    preference stage (replay data `replay`) into `ablation-<name>`; the full variant's warm-up is
    also `ablation-no-bicpo` (the full model without BICPO)."""
    for name, variant in ABLATIONS.items():
        warmup = bicpo_bundles(robot, data, out / "ablations" / name, seed=seed, config=config, budget=config.ablation,
                               variant=variant)["warmup"]  # fmt: skip
        if name == "full" and not _done(bundles / "ablation-no-bicpo"):
            shutil.copytree(warmup, bundles / "ablation-no-bicpo", dirs_exist_ok=True)
        if not _done(bundles / f"ablation-{name}"):
            preference_stage(robot, warmup, replay, out / "preference" / f"ablation-{name}", bundles / f"ablation-{name}",
                             None, seed=seed, config=config)  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    robot_parser = argparse.ArgumentParser(add_help=False)
    robot_parser.add_argument("--robot", default="panda")
    defaults = robot_config(robot_parser.parse_known_args(argv)[0].robot)
    parser = argparse.ArgumentParser(description="Build every policy bundle of a robot from scratch (defaults: "
                                     "that robot's budget, `robot_config`).")
    parser.add_argument("--robot", required=True, choices=robots.available_robots())
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--demonstrations", type=positive_int, default=defaults.demonstrations)
    parser.add_argument("--instructions-per-scene", type=positive_int, default=defaults.instructions_per_scene)
    parser.add_argument("--steps", type=positive_int, default=defaults.bicpo.steps, help="BICPO-VLA imitation steps")
    parser.add_argument("--warmup-steps", type=non_negative_int, default=defaults.bicpo.warmup_steps)
    parser.add_argument("--lr", type=positive_float, default=defaults.bicpo.lr, help="BICPO-VLA peak learning rate")
    parser.add_argument("--warmup-lr", type=positive_float, default=defaults.bicpo.warmup_lr,
                        help="BICPO-VLA warm-up peak learning rate")
    parser.add_argument("--proprio", choices=PROPRIO_KINDS, default=defaults.bicpo.proprio)
    parser.add_argument("--history-dropout", type=fraction, default=defaults.bicpo.history_dropout)
    parser.add_argument("--warmup-trains", choices=TRAINED_SCOPES, default=defaults.bicpo.warmup_trains,
                        help="what the BICPO-VLA warm-up updates")
    parser.add_argument("--continued", type=segments, default=defaults.bicpo.continued, metavar="STEPS@LR,...",
                        help="BICPO-VLA imitation segments after --steps, each on a fresh cosine schedule ('none')")
    parser.add_argument("--host-steps", type=positive_int, default=defaults.host_steps)
    parser.add_argument("--host-lr", type=positive_float, default=defaults.host_lr)
    parser.add_argument("--host-continued", type=segments, default=defaults.host_continued, metavar="STEPS@LR,...",
                        help="the hosts' imitation segments after --host-steps ('none')")
    parser.add_argument("--compile", dest="compiled", action=argparse.BooleanOptionalAction, default=defaults.compiled,
                        help="compile BICPO-VLA's networks in its trainings (torch.compile; eager where it cannot)")
    parser.add_argument("--dpo-episodes", type=positive_int, default=defaults.dpo_episodes,
                        help="full-length episodes whose requests each preference stage records")
    parser.add_argument("--preference-stages", nargs="+", default=list(defaults.preference_stages),
                        choices=[reference for reference, _, _ in PREFERENCE_STAGES],
                        help="the references whose preference stage runs")
    parser.add_argument("--dpo-steps", type=non_negative_int, default=defaults.dpo_steps)
    parser.add_argument("--dpo-lr", type=positive_float, default=defaults.dpo_lr)
    parser.add_argument("--dpo-window", type=positive_int, default=defaults.candidates.energy_window,
                        help="score the preference energies on this many entries from the handoff (default: the whole chunk)")
    parser.add_argument("--dpo-trains", choices=DPO_SCOPES, default=defaults.dpo_trains,
                        help="what BICPO-VLA's DPO and SFT update")
    parser.add_argument("--ranking", choices=("unbounded", "bounded"),
                        default="unbounded" if defaults.candidates.rank_unbounded else "bounded",
                        help="rank candidates by the IK's targets before (unbounded) or after its stream bound")
    parser.add_argument("--dpo-beta-scale", type=positive_float, default=defaults.dpo_beta_scale,
                        help="each preference stage's beta over its pairs' mean energy")
    parser.add_argument("--corrections", type=non_negative_int, default=defaults.corrections,
                        help="correction episodes per round (0: demonstrations only)")
    parser.add_argument("--correction-steps", type=positive_int, default=defaults.correction_steps,
                        help="imitation steps of the policy that drives each round of corrections")
    parser.add_argument("--hosts", nargs="+", choices=HOSTS, default=list(defaults.hosts),
                        help="hosts trained beside BICPO-VLA (flow-matching is required: RTC guides it)")
    parser.add_argument("--no-ablations", dest="ablations", action="store_false", default=defaults.ablations,
                        help="skip table 4's variants")
    args = parser.parse_args(argv)
    if "flow-matching" not in args.hosts:
        parser.error("--hosts must include flow-matching: RTC is its guided sampler")
    config = dataclasses.replace(
        defaults, demonstrations=args.demonstrations, instructions_per_scene=args.instructions_per_scene,
        bicpo=dataclasses.replace(defaults.bicpo, steps=args.steps, warmup_steps=args.warmup_steps, lr=args.lr,
                                  warmup_lr=args.warmup_lr, proprio=args.proprio,
                                  history_dropout=args.history_dropout, continued=args.continued,
                                  warmup_trains=args.warmup_trains),
        host_steps=args.host_steps, host_lr=args.host_lr, host_continued=args.host_continued,
        dpo_episodes=args.dpo_episodes, preference_stages=tuple(args.preference_stages), compiled=args.compiled,
        dpo_steps=args.dpo_steps, dpo_lr=args.dpo_lr,
        dpo_beta_scale=args.dpo_beta_scale, hosts=tuple(args.hosts),
        candidates=dataclasses.replace(defaults.candidates, energy_window=args.dpo_window,
                                       rank_unbounded=args.ranking == "unbounded"),
        dpo_trains=args.dpo_trains,
        corrections=args.corrections, correction_steps=args.correction_steps,
        ablations=args.ablations,
    )  # fmt: skip
    print(build_all(args.robot, args.out, seed=args.seed, config=config))


if __name__ == "__main__":
    main()
