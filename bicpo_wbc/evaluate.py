"""Evaluation: fixed-seed episode sets in the asynchronous executor, with confidence intervals.

A `Method` is a policy bundle plus an execution strategy (how many same-condition candidates a
request samples, best-of-N by J_cont, `bicpo_wbc.runtime.selection`; how a new chunk joins the
queued commands, `bicpo_wbc.runtime.handoff_merge`), or the scripted expert (`expert_method`: the
suite's planners that made the demonstrations, mapped with their own IK configuration; the upper
bound of a table). Every method runs on the same episodes: episode i resets the
suite's scene with seed (seed, i) and draws its instruction (or chain) from that state, so the
methods face identical scenes and instructions. Per episode: success of each instruction, the
chain depth reached, and the mean J_jump and J_trend of its handoffs (joint space, channel
scales, eq:preference_cost). Each table reports per row the mean costs per handoff with
bootstrap intervals over episodes, the seam ratio, the share of catastrophic handoffs, the
servo setpoint's lag behind the last command at the handoff, and the costs of the successful
episodes, and under it the first row paired against the others
(`bicpo_wbc.stats`: success difference and McNemar test, cost ratios).

    python -m bicpo_wbc.evaluate --bundle bicpo_wbc/checkpoints/panda/flow-matching --best-of 1,8

evaluates bundles (one row per bundle and candidate count, `--merge`, `--delay`, `--expert`
adds the scripted expert's row) on `--episodes` of the named episode set `--seeds` and prints
the table and its paired comparison (`--json` writes the rows); the paper's tables are
`bicpo_wbc.tables`.

Parallel episodes: with `workers` > 1 every episode of every row is one job for a pool of
worker processes (`worker_context`), each with torch on one thread; a job is a picklable `_EpisodeJob` and its
result depends on nothing but the job (the scene is reset from the episode's seed, the policy
source and the delay schedule get generators of their own), so the results, put back in episode
order, are those of `workers=1`, number for number.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from bicpo_wbc import stats
from bicpo_wbc.episode_store import EpisodeStore
from bicpo_wbc.episodes import EpisodeResult, SourceFactory, expert_factory, run_episode
from bicpo_wbc.errors import BicpoError
from bicpo_wbc.runtime.bundle import Bundle, load_bundle
from bicpo_wbc.runtime.costs import seam_ratios
from bicpo_wbc.runtime.executor import ChunkMapper, DelaySchedule, FixedDelay, RandomDelay
from bicpo_wbc.runtime.handoff_merge import MERGES, Merge
from bicpo_wbc.runtime.selection import BestOfSource
from bicpo_wbc.runtime.source import bundle_source, policy_ik_config
from bicpo_wbc.sim import Scene, make_scene, sample_chain, sample_task, scene_observer
from controllers.ik import ChunkIK, IKConfig
from controllers.safety import IKConfigError

#: Simulated time a policy gets per instruction, s.
POLICY_SECONDS = {"panda": 20.0, "aloha": 25.0}
#: The scripted expert's row: its name, and its control cycles between requests (the stride
#: its demonstrations were recorded with, `bicpo_wbc.episodes.expert_episode`).
EXPERT_ROW = "scripted expert (upper bound)"
EXPERT_HORIZON = 8
#: The named episode sets: episode i of a set is seeded (seed, i) (`_run_job`), so sets with
#: different seeds share no episode. "dev" is for every choice (hyperparameters, sampling steps,
#: beta, learning rates; every choice made before these sets existed was made on seed 0),
#: "test" only for the reported tables, "preference" for the requests a preference stage
#: learns from (`bicpo_wbc.pipeline.preference_data`), "held-out" for the requests that
#: measure it offline (`bicpo_wbc.offline`).
SEED_SETS = {"dev": 0, "test": 1000, "preference": 2000, "held-out": 3000}
#: A handoff with J_jump above this (rad^2) is catastrophic: the robot feels it.
CATASTROPHIC_JUMP = 0.05


class EvaluationError(BicpoError, ValueError):
    """A bad evaluation argument: an unknown merge, method kind or table (`bicpo_wbc.tables`), a
    candidate or worker count below 1."""


@dataclass(frozen=True)
class Method:
    """A row of a table: a bundle folder (or the scripted expert), how many candidates each
    request samples, and how its chunks are merged at the handoff.
    `sampling_steps`, when given, replaces a BICPO-VLA bundle's BicpoConfig.sampling_steps (1:
    the paper's two expert evaluations); other kinds ignore it. `best_of` N > 1 executes the
    valid one of N same-condition candidates with the lowest J_cont (`bicpo_wbc.runtime.selection`,
    mapped with the row's own IK); 1 is plain sampling. `kind` "expert" is the scripted expert
    instead of a policy (no bundle; build it with `expert_method`). `ik` overrides fields of the
    policy's IK configuration (`policy_ik_config`), as (name, value) pairs, e.g.
    (("seed", "command"), ("stream_acceleration", 0.5)).

    Raises:
        EvaluationError: an unknown kind, a policy without a bundle, an expert with one, best_of
            below 1 or above 1 for the expert, IK overrides on the expert's row.
    """

    name: str
    bundle: Path | None
    merge: str = "replace"
    sampling_steps: int | None = None
    kind: Literal["policy", "expert"] = "policy"
    best_of: int = 1
    ik: tuple[tuple[str, object], ...] = ()

    def __post_init__(self):
        if self.kind not in ("policy", "expert"):
            raise EvaluationError(f"method {self.name!r}: kind {self.kind!r}, expected 'policy' or 'expert'")
        if self.best_of < 1 or (self.kind == "expert" and self.best_of != 1):
            wanted = "1 for the scripted expert" if self.kind == "expert" else "at least 1"
            raise EvaluationError(f"method {self.name!r}: best_of = {self.best_of}, expected {wanted}")
        if self.ik and self.kind == "expert":
            raise EvaluationError(f"method {self.name!r}: the scripted expert keeps its own IK configuration")
        if (self.bundle is None) != (self.kind == "expert"):
            wanted = "no bundle" if self.kind == "expert" else "a bundle folder"
            raise EvaluationError(
                f"method {self.name!r} of kind {self.kind!r}: bundle {self.bundle}, expected {wanted}"
            )

    def ik_config(self, robot: str) -> IKConfig:
        """The IK configuration of this row's policy on `robot`: `policy_ik_config` with `ik`.

        Raises:
            IKConfigError: an override that names no IKConfig field, or a bad value.
        """
        return policy_ik_config(robot, **dict(self.ik))


def seed_set(name: str) -> int:
    """The seed of the named episode set ("dev" or "test", SEED_SETS).

    Raises:
        EvaluationError: an unknown name.
    """
    if name not in SEED_SETS:
        raise EvaluationError(f"seed set {name!r}: known sets are {sorted(SEED_SETS)}")
    return SEED_SETS[name]


def expert_method(name: str = EXPERT_ROW, merge: str = "replace") -> Method:
    """The scripted expert as a row: the suite's planners (`bicpo_wbc.episodes.expert_factory`)
    through the same executor, delay schedule and episodes as the policies, its chunks mapped
    with the experts' own IK configuration (`IKConfig.for_robot`) on the scene's
    table, a request every EXPERT_HORIZON cycles."""
    return Method(name, None, merge, kind="expert")


@dataclass
class MethodResult:
    """Per-episode outcomes of one method (of `kind`, `Method`) under one delay setting on the
    episode set `seed` (episode i seeded (seed, i)); `policy_errors` holds what each request that
    raised in the policy said (the executor skipped those requests).

    Per episode: `success` of each instruction, chain `depth`, the mean `jump` and `trend` of its
    handoffs, and of each handoff (H_i,) its J_jump (`handoff_jump`), J_trend (`handoff_trend`),
    seam ratio (`seam`, `bicpo_wbc.runtime.costs.seam_ratios`) and the servo setpoint's lag
    behind the last command (`handoff_lag`, `HandoffRecord.lag`), rad^2 and dimensionless.
    """

    name: str
    delay: str
    kind: Literal["policy", "expert"] = "policy"
    seed: int = 0
    success: list[list[bool]] = field(default_factory=list)
    depth: list[int] = field(default_factory=list)
    jump: list[float] = field(default_factory=list)
    trend: list[float] = field(default_factory=list)
    handoff_jump: list[np.ndarray] = field(default_factory=list)
    handoff_trend: list[np.ndarray] = field(default_factory=list)
    seam: list[np.ndarray] = field(default_factory=list)
    handoff_lag: list[np.ndarray] = field(default_factory=list)
    results: list[EpisodeResult] = field(default_factory=list)
    policy_errors: list[str] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        """Share of episodes whose first instruction succeeded."""
        return float(np.mean([s[0] for s in self.success])) if self.success else 0.0

    def paired(self) -> dict:
        """The row as `bicpo_wbc.stats.compare_paired` takes it: per episode (episodes,) the
        first instruction's success, the summed J_jump and J_trend, the handoff count, and the
        episode's identity (seed, i)."""
        return {
            "success": np.array([s[0] for s in self.success], dtype=bool),
            "jump_sums": np.array([np.sum(h) for h in self.handoff_jump], dtype=np.float64),
            "trend_sums": np.array([np.sum(h) for h in self.handoff_trend], dtype=np.float64),
            "counts": np.array([len(h) for h in self.handoff_jump], dtype=np.float64),
            "seeds": [(self.seed, i) for i in range(len(self.success))],
        }


def single_threaded() -> None:
    """Run torch on one thread. Closed-loop episodes amplify floating-point differences, and the
    order in which torch sums depends on its thread count (the main job's 10 Panda episodes:
    BICPO-VLA 30% and 60% without continuation on one thread, 20% and 50% on two), so the
    evaluations pin it and their numbers do not depend on the machine's core count. Batch-1
    inference of these small policies runs as fast on one thread."""
    import torch

    torch.set_num_threads(1)


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """torch on one thread inside the block (as in the worker processes), restored after it."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denominator = 1 + z * z / trials
    center = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, center - half), min(1.0, center + half)


def delay_schedule(delay: str, rng: np.random.Generator) -> DelaySchedule:
    """"4": a fixed k; "3,4,5": k drawn uniformly from the set for each request; "random": the
    same as "3,4,5"; "wallclock": the rollout assumes k = 4, the measured latency decides."""
    if delay == "random":
        return RandomDelay((3, 4, 5), rng)
    if delay == "wallclock":
        return FixedDelay(4)
    values = tuple(int(v) for v in delay.split(","))
    return FixedDelay(values[0]) if len(values) == 1 else RandomDelay(values, rng)


@dataclass(frozen=True)
class Setting:
    """What one row of a table evaluates: a method under a delay setting ("4", "3,4,5",
    "random" or "wallclock", `delay_schedule`) on single instructions (chain_length 1) or on
    chains of `chain_length` instructions."""

    method: Method
    delay: str = "random"
    chain_length: int = 1


@dataclass(frozen=True)
class _EpisodeJob:
    """Episode `index` of a setting's fixed episode set (seed, 0..episodes-1): everything a
    worker process needs to run it, picklable."""

    setting: Setting
    robot: str
    seed: int
    index: int
    max_seconds: float

    def stored_as(self, digest: Callable[[str | Path], str]) -> dict:
        """The episode as `bicpo_wbc.episode_store` keys it: the row's name left out (it changes
        nothing the episode runs), the bundle as `digest(path)`."""
        method = dataclasses.asdict(self.setting.method)
        method.pop("name")
        method["bundle"] = None if self.setting.method.bundle is None else digest(self.setting.method.bundle)
        return {"method": method, "delay": self.setting.delay, "chain_length": self.setting.chain_length,
                "robot": self.robot, "seed": self.seed, "index": self.index, "max_seconds": self.max_seconds}  # fmt: skip


def evaluate_method(
    method: Method,
    robot: str,
    *,
    episodes: int,
    delay: str = "random",
    chain_length: int = 1,
    seed: int = 0,
    progress: bool = True,
    workers: int = 1,
) -> MethodResult:
    """Run `method` on the fixed episode set (seed, 0..episodes-1); `evaluate_settings` with
    one setting."""
    setting = Setting(method, delay, chain_length)
    return evaluate_settings([setting], robot, episodes=episodes, seed=seed, progress=progress, workers=workers)[0]


def evaluate_settings(
    settings: Sequence[Setting],
    robot: str,
    *,
    episodes: int,
    seed: int = 0,
    progress: bool = True,
    workers: int = 1,
    max_seconds: float | None = None,
    store: EpisodeStore | None = None,
) -> list[MethodResult]:
    """Run every setting on the same fixed episode set (seed, 0..episodes-1), one result per
    setting in the order given.

    Args:
        settings: the rows.
        robot: the suite ("panda" or "aloha").
        episodes: episodes per setting.
        seed: seed of the episode set.
        progress: show a progress bar over all episodes.
        workers: 1 runs the episodes one after another in this process (torch on one thread
            meanwhile); more runs them in that many worker processes (torch on one thread
            each), with the same results.
        max_seconds: simulated time each instruction gets, s (default POLICY_SECONDS[robot]).
        store: where finished episodes are kept (`bicpo_wbc.episode_store`): an episode found
            there is not run again, and each one that runs is kept as it finishes, so an
            interrupted call resumes; None runs every episode and keeps none.

    Raises:
        EvaluationError: workers < 1 or a setting's merge is unknown.
        BundleError: a setting's bundle is missing, corrupt or made for another robot (raised
            before any episode runs).
    """
    if workers < 1:
        raise EvaluationError(f"workers = {workers}: expected at least 1")
    for setting in settings:
        if setting.method.merge not in MERGES:
            raise EvaluationError(f"unknown merge {setting.method.merge!r}; known: {sorted(MERGES)}")
    for bundle in dict.fromkeys(setting.method.bundle for setting in settings if setting.method.kind == "policy"):
        load_bundle(bundle, robot=robot)
    from robots import robot_spec

    scales = robot_spec(robot).channel_scales
    seconds = POLICY_SECONDS[robot] if max_seconds is None else max_seconds
    jobs = [_EpisodeJob(setting, robot, seed, i, seconds) for setting in settings for i in range(episodes)]
    outcomes = [None if store is None else store.load(job) for job in jobs]
    missing = [j for j, outcome in enumerate(outcomes) if outcome is None]
    bar = functools.partial(tqdm, total=len(missing), desc=f"{robot} episodes", disable=not progress, leave=False)
    if workers == 1 or len(missing) <= 1:
        with _one_torch_thread():
            try:
                finished = (_run_job(jobs[j]) for j in missing)
                _collect(bar(finished), missing, jobs, outcomes, store)
            finally:
                _workbench.cache_clear()
    else:
        pool = ProcessPoolExecutor(min(workers, len(missing)), mp_context=worker_context(), initializer=single_threaded)
        try:
            _collect(bar(pool.map(_run_job, [jobs[j] for j in missing])), missing, jobs, outcomes, store)
        finally:  # an episode that raised cancels the episodes not yet started
            pool.shutdown(cancel_futures=True)
    results = []
    for j, setting in enumerate(settings):
        result = MethodResult(setting.method.name, setting.delay, setting.method.kind, seed)
        for episode in outcomes[j * episodes : (j + 1) * episodes]:
            handoffs = list(episode.log.handoffs)
            result.success.append(list(episode.success))
            result.depth.append(episode.depth)
            result.jump.append(episode.jump)
            result.trend.append(episode.trend)
            result.handoff_jump.append(np.array([h.jump for h in handoffs], dtype=np.float64))
            result.handoff_trend.append(np.array([h.trend for h in handoffs], dtype=np.float64))
            result.handoff_lag.append(np.array([h.lag for h in handoffs], dtype=np.float64))
            commands = np.array(list(episode.log.commands), dtype=np.float64).reshape(-1, len(scales))
            cycles = np.array([h.cycle for h in handoffs], dtype=np.int64)
            result.seam.append(seam_ratios(commands, cycles, scales))
            result.results.append(episode)
            result.policy_errors += [e.detail for e in episode.log.events if e.kind == "source_error"]
        results.append(result)
    return results


def _collect(finished, missing: list[int], jobs: list[_EpisodeJob], outcomes: list, store: EpisodeStore | None):
    """Put each finished episode (in the order of `missing`, indices into `jobs`) into
    `outcomes`, keeping it in `store` as it arrives."""
    for j, result in zip(missing, finished):
        outcomes[j] = result
        if store is not None:
            store.save(jobs[j], result)


def worker_context() -> multiprocessing.context.BaseContext:
    """How worker processes start: forked from a fresh server process that imported this module
    once ("forkserver"; each worker then starts without importing torch, MuJoCo and Pinocchio
    again), or "spawn" where the platform has no forkserver. Neither forks this process, whose
    torch may already run threads."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([__name__])
    return context


@dataclass(frozen=True)
class _Bench:
    """What a process needs to run a method's episodes: its scene, its IK and the chunk mapper
    made from it, its merge, the control cycles between requests, its bundle (None for the
    scripted expert) and the candidates per request (`Method.best_of`)."""

    scene: Scene
    ik: ChunkIK
    mapper: ChunkMapper
    merge: Merge
    horizon: int
    bundle: Bundle | None
    best_of: int = 1

    def factory(self, seed: int, episode: int) -> SourceFactory:
        """The source factory of episode `episode` of the set `seed`."""
        if self.bundle is None:
            return expert_factory()
        bundle, ik, best_of = self.bundle, self.ik, self.best_of
        selection = {"source_class": BestOfSource, "ik": ik, "candidates": best_of} if best_of > 1 else {}
        return lambda scene, task, rng: bundle_source(
            bundle, scene_observer(scene), scene.robot, task.instruction, seed=seed * 100_003 + episode, **selection
        )


@functools.lru_cache(maxsize=4)
def _workbench(method: Method, robot: str, stamp: tuple[int, int]) -> _Bench:
    """A method's bench, built once per process and bundle version (`stamp`: the mtime in ns and
    size of its bundle.json; (0, 0) for the expert)."""
    scene = make_scene(robot)
    if method.kind == "expert":
        ik = ChunkIK(scene.robot, IKConfig.for_robot(scene.robot.spec), table=scene.table)
        return _Bench(scene, ik, ik.mapper("task"), MERGES[method.merge](), EXPERT_HORIZON, None)
    bundle = load_bundle(method.bundle, robot=robot)
    if method.sampling_steps is not None and bundle.kind == "bicpo":
        bundle.policy.config = dataclasses.replace(bundle.policy.config, sampling_steps=method.sampling_steps)
    ik = ChunkIK(scene.robot, method.ik_config(robot), table=scene.table)
    mapper = ik.mapper(bundle.layout.action_space, accept_infeasible=True)
    return _Bench(scene, ik, mapper, MERGES[method.merge](), bundle.layout.stride, bundle, method.best_of)


def _bench(job: _EpisodeJob) -> _Bench:
    method = job.setting.method
    if method.kind == "expert":
        return _workbench(method, job.robot, (0, 0))
    info = (method.bundle / "bundle.json").stat()
    return _workbench(method, job.robot, (info.st_mtime_ns, info.st_size))


def _run_job(job: _EpisodeJob, bench: _Bench | None = None, on_cycle=None) -> EpisodeResult:
    """One episode; its result is a function of `job` alone (module-level, so that worker
    processes can run it). `bench` (default: the job's, `_bench`) and `on_cycle` (called after
    every control cycle, e.g. to render a frame) are for `render_episode`."""
    setting, seed, i = job.setting, job.seed, job.index
    bench = _bench(job) if bench is None else bench
    scene = bench.scene
    rng = np.random.default_rng([seed, i])
    scene.reset(rng)
    chain = setting.chain_length
    tasks = sample_task(scene, rng) if chain == 1 else sample_chain(scene, rng, chain)
    return run_episode(
        scene,
        tasks,
        bench.factory(seed, i),
        bench.mapper,
        delay_schedule(setting.delay, np.random.default_rng([seed, i, 1])),
        bench.horizon,
        job.max_seconds,
        rng,
        merge=bench.merge,
        wallclock=setting.delay == "wallclock",
        on_cycle=on_cycle,
    )


def row_summary(r: MethodResult, *, resamples: int = stats.DEFAULT_RESAMPLES, seed: int = 0) -> dict:
    """Every number of a row, JSON-ready.

    Success is the first instruction's, with its Wilson interval. Costs are means per handoff,
    pooled over the episodes, with 95% cluster bootstrap intervals over episodes
    (`bicpo_wbc.stats.pooled_mean_interval`, `resamples` draws from `seed`) as [mean, low, high];
    beside them the median J_jump over handoffs, the handoffs with J_jump > CATASTROPHIC_JUMP,
    the mean and median seam ratio (handoffs where it is defined), the mean setpoint lag and the
    handoffs where it exceeds CATASTROPHIC_JUMP, and the mean costs over the episodes whose first
    instruction succeeded (nan without any).

    Raises:
        StatsError: a row without episodes.
    """
    row = r.paired()
    n, wins = len(r.success), int(row["success"].sum())
    common = {"resamples": resamples, "seed": seed}
    jumps = np.concatenate(r.handoff_jump) if r.handoff_jump else np.zeros(0)
    seams = np.concatenate(r.seam) if r.seam else np.zeros(0)
    seams = seams[~np.isnan(seams)]
    lags = np.concatenate(r.handoff_lag) if r.handoff_lag else np.zeros(0)
    ok = row["success"]
    counts_ok = row["counts"][ok].sum()
    return {
        "method": r.name,
        "kind": r.kind,
        "delay": r.delay,
        "seed": r.seed,
        "episodes": n,
        "success_rate": wins / max(n, 1),
        "success_ci95": list(wilson_interval(wins, n)),
        "j_jump": stats.pooled_mean_interval(row["jump_sums"], row["counts"], **common).as_list(),
        "j_trend": stats.pooled_mean_interval(row["trend_sums"], row["counts"], **common).as_list(),
        "handoffs": int(jumps.size),
        "j_jump_median": float(np.median(jumps)) if jumps.size else math.nan,
        "catastrophic_threshold": CATASTROPHIC_JUMP,
        "catastrophic_handoffs": int(np.sum(jumps > CATASTROPHIC_JUMP)),
        "catastrophic_share": float(np.mean(jumps > CATASTROPHIC_JUMP)) if jumps.size else math.nan,
        "seam_ratio_mean": float(np.mean(seams)) if seams.size else math.nan,
        "seam_ratio_median": float(np.median(seams)) if seams.size else math.nan,
        "seam_ratio_handoffs": int(seams.size),
        "setpoint_lag_mean": float(np.mean(lags)) if lags.size else math.nan,
        "setpoint_lag_above_threshold": int(np.sum(lags > CATASTROPHIC_JUMP)),
        "successes": {
            "episodes": wins,
            "j_jump": float(row["jump_sums"][ok].sum() / counts_ok) if counts_ok else math.nan,
            "j_trend": float(row["trend_sums"][ok].sum() / counts_ok) if counts_ok else math.nan,
        },
        "depth": list(r.depth),
        "avg_length": stats.mean_interval(np.array(r.depth, dtype=np.float64), **common).as_list(),
    }


def _cost(interval: list[float]) -> str:
    mean, low, high = interval
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.2e} [{low:.1e}, {high:.1e}]"


def _value(x: float, spec: str) -> str:
    return "n/a" if math.isnan(x) else format(x, spec)


def _shared_columns(s: dict) -> str:
    """J_jump, J_trend, seam ratio, catastrophic share, setpoint lag and success-only J_jump of a
    row."""
    share = _value(s["catastrophic_share"], ".1%") + f" ({s['catastrophic_handoffs']}/{s['handoffs']})"
    seam = _value(s["seam_ratio_mean"], ".2f") + " (" + _value(s["seam_ratio_median"], ".2f") + ")"
    lag = _value(s["setpoint_lag_mean"], ".1e") + f" ({s['setpoint_lag_above_threshold']})"
    return (f"{_cost(s['j_jump'])} | {_cost(s['j_trend'])} | {seam} | {share} | {lag} | "
            f"{_value(s['successes']['j_jump'], '.2e')} |")  # fmt: skip


_COST_HEADER = (f"J_jump (rad²) [95% CI] | J_trend (rad²) [95% CI] | seam ratio mean (median) | "
                f"J_jump > {CATASTROPHIC_JUMP} | setpoint lag (rad²), mean (> {CATASTROPHIC_JUMP}) | "
                f"J_jump, successes |")  # fmt: skip


def table(results: list[MethodResult], *, chains: bool = False) -> str:
    """A Markdown table: SR with its Wilson interval (for chains, success at depth 1..5 and the
    average chain length with its bootstrap interval instead), mean J_jump and J_trend per
    handoff with 95% bootstrap intervals over episodes, the mean (median) seam ratio, the share
    of handoffs with J_jump > CATASTROPHIC_JUMP, the mean setpoint lag (with the handoffs where it
    exceeds that threshold), and the mean J_jump of the successful episodes (`row_summary`)."""
    summaries = [row_summary(r) for r in results]
    if chains:
        depths = " | ".join(f"depth {d}" for d in range(1, 6))
        lines = [f"| method | k | {depths} | avg. length [95% CI] | {_COST_HEADER}", "|" + "---|" * 14]
        for r, s in zip(results, summaries):
            depth = np.array(r.depth)
            rates = [f"{np.mean(depth >= d):.0%}" for d in range(1, 6)]
            mean, low, high = s["avg_length"]
            lines.append(f"| {r.name} | {r.delay} | " + " | ".join(rates) + f" | {mean:.2f} [{low:.2f}, {high:.2f}] | "
                         + _shared_columns(s))  # fmt: skip
        return "\n".join(lines + _error_notes(results))
    lines = [f"| method | k | episodes | SR (95% CI) | {_COST_HEADER}", "|" + "---|" * 10]
    for r, s in zip(results, summaries):
        low, high = s["success_ci95"]
        lines.append(
            f"| {r.name} | {r.delay} | {s['episodes']} | {s['success_rate']:.0%} ({low:.0%}-{high:.0%}) | "
            + _shared_columns(s)
        )
    return "\n".join(lines + _error_notes(results))


def paired_comparisons(
    results: list[MethodResult], reference: int = 0, *, resamples: int = stats.DEFAULT_RESAMPLES, seed: int = 0
) -> list[tuple[int, stats.PairedComparison]]:
    """The reference row against every other row of the same delay setting, on the same
    episodes: `bicpo_wbc.stats.compare_paired` with the other row as A and the reference as B
    (a success difference of reference minus row, cost ratios of reference over row), as
    (index of the row in `results`, comparison).

    Raises:
        StatsError: a row ran on other episodes than the reference (count or seed).
    """
    if not results:
        return []
    ref = results[reference]
    pairs = []
    for j, r in enumerate(results):
        if j != reference and r.delay == ref.delay:
            pairs.append((j, stats.compare_paired(r.paired(), ref.paired(), resamples=resamples, seed=seed)))
    return pairs


def comparison_table(results: list[MethodResult], reference: int = 0, *, rows: Sequence[int] | None = None) -> str:
    """Markdown of `paired_comparisons`: the reference row minus (over) each other row of its
    delay setting (only those of `rows`, indices into `results`, when given); empty without
    another such row."""
    pairs = [(j, c) for j, c in paired_comparisons(results, reference) if rows is None or j in rows]
    if not pairs:
        return ""
    ref = results[reference]
    intro = f"Paired against {ref.name} (k = {ref.delay}), on the same {pairs[0][1].episodes} episodes; "
    return _comparison_markdown(intro, f"{ref.name} against", f"only row, only {ref.name}",
                                [(results[j].name, c) for j, c in pairs])  # fmt: skip


def variant_comparison_table(results: list[MethodResult], variants: Sequence[tuple[str, str]]) -> str:
    """Markdown: each (base, variant) pair of row names, the variant row paired against its
    base row on the same episodes (`bicpo_wbc.stats.compare_paired`: success difference variant
    minus base, cost ratios variant over base); pairs with a row absent from `results` are left
    out, and the table is empty without a pair.

    Raises:
        StatsError: a variant ran on other episodes than its base (count or seed).
    """
    by_name = {(r.name, r.delay): r for r in results}
    entries = []
    for base, variant in variants:
        for delay in dict.fromkeys(r.delay for r in results):
            if (base, delay) in by_name and (variant, delay) in by_name:
                a, b = by_name[base, delay], by_name[variant, delay]
                entries.append((f"{variant} (k = {delay}) against {base}", stats.compare_paired(a.paired(), b.paired())))
    if not entries:
        return ""
    intro = f"Each variant paired against its base row, on the same {entries[0][1].episodes} episodes; "
    return _comparison_markdown(intro, "variant against base", "only base, only variant", entries,
                                order="variant minus base, ratios variant over base")  # fmt: skip


def _comparison_markdown(intro: str, first_column: str, discordant: str,
                         entries: list[tuple[str, stats.PairedComparison]], *,
                         order: str = "ratios of mean cost per handoff") -> str:  # fmt: skip
    """The table of paired comparisons under `intro`, saying `order` (which way the differences
    and ratios go): one line per (row label, comparison)."""
    lines = [
        f"{intro}95% paired bootstrap intervals over episodes ({stats.DEFAULT_RESAMPLES} resamples), {order}, "
        "McNemar exact test on the discordant episodes:",
        "",
        f"| {first_column} | SR difference [95% CI] | McNemar p ({discordant}) | J_jump ratio [95% CI] | J_trend ratio [95% CI] |",
        "|---|---|---|---|---|",
    ]
    for label, c in entries:
        d = c.success_difference
        ratios = [
            "n/a" if math.isnan(x.estimate) else f"{x.estimate:.2f} [{x.low:.2f}, {x.high:.2f}]"
            for x in (c.jump_ratio, c.trend_ratio)
        ]
        lines.append(
            f"| {label} | {d.estimate:+.0%} [{d.low:+.0%}, {d.high:+.0%}] | {c.mcnemar_p:.3f} "
            f"({c.discordant[0]}, {c.discordant[1]}) | {ratios[0]} | {ratios[1]} |"
        )
    return "\n".join(lines)


def _error_notes(results: list[MethodResult]) -> list[str]:
    """Lines under a table for the rows whose policy raised: their numbers measure a failure."""
    notes = [
        f"{r.name} (k = {r.delay}): {len(r.policy_errors)} requests raised in the policy and were skipped "
        f"(first: {r.policy_errors[0]})"
        for r in results
        if r.policy_errors
    ]
    return ["", *notes] if notes else []


def as_json(results: list[MethodResult], reference: int | None = 0) -> list[dict]:
    """JSON-ready rows (`row_summary`, nan as None); with a `reference` row, every other row of
    its delay setting carries "paired": the reference against it (`paired_comparisons`)."""
    rows = [row_summary(r) for r in results]
    if reference is not None and results:
        for j, c in paired_comparisons(results, reference):
            rows[j]["paired"] = {
                "reference": results[reference].name,
                "episodes": c.episodes,
                "success_difference": c.success_difference.as_list(),
                "discordant": list(c.discordant),
                "mcnemar_p": c.mcnemar_p,
                "jump_ratio": c.jump_ratio.as_list(),
                "trend_ratio": c.trend_ratio.as_list(),
            }
    return _nan_to_none(rows)


def _nan_to_none(x):
    """`x` with every nan float replaced by None (JSON null)."""
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_nan_to_none(v) for v in x]
    return None if isinstance(x, float) and math.isnan(x) else x


def _trace(axis, result: MethodResult, channel: int, cycles: int, color, style: str) -> None:
    """One method's command of `channel` over its first episode's first `cycles`, handoffs as dots."""
    commands = np.array(list(result.results[0].log.commands))[:cycles, channel]
    axis.plot(commands, style, color=color, lw=1.4)
    marks = [h.cycle for h in result.results[0].log.handoffs if h.cycle < len(commands)]
    axis.plot(marks, commands[marks], "o", ms=3.5, color=color)


def plot_handoffs(
    results: list[MethodResult],
    path: Path,
    *,
    pairs: tuple[tuple[str, str], ...] = (),
    channel: int = 0,
    cycles: int = 160,
) -> Path:
    """One PNG: handoff traces of one joint's command (first episode, handoffs marked) and the
    distribution of J_jump and J_trend per method. With `pairs` of (base, fine-tuned) method
    names, one trace panel per pair present in `results` (e.g. base vs DPO); otherwise one
    panel with every method. Each method keeps one color and line style in every panel; the
    method names are in one legend under the panels, wrapped, and every label reads
    horizontally."""
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    by_name = {r.name: r for r in results if r.results}
    groups = [tuple(by_name[n] for n in pair) for pair in pairs if all(n in by_name for n in pair)]
    groups = groups or [tuple(by_name.values())]
    palette = plt.get_cmap("tab10" if len(results) <= 10 else "tab20").colors
    styles = ("-", "--", "-.", ":")
    look = {r.name: (palette[i % len(palette)], styles[i % len(styles)]) for i, r in enumerate(results)}
    with plt.rc_context({"font.size": 10, "axes.titlesize": 11, "legend.fontsize": 9}):
        fig, axes = plt.subplots(
            1, len(groups) + 1, figsize=(4.6 * len(groups) + 5.4, 4.6 + 0.3 * math.ceil(len(results) / 2)),
            squeeze=False, layout="constrained",
        )  # fmt: skip
        for axis, group in zip(axes[0], groups):
            for result in group:
                _trace(axis, result, channel, cycles, *look[result.name])
            axis.set_xlabel("control cycle")
            axis.set_ylabel(f"command, channel {channel} (rad)")
            axis.set_title("first episode's command (dots: handoffs)")
        costs = axes[0][-1]
        n = len(results)
        for g, (label, values) in enumerate((("J_jump", lambda r: r.jump), ("J_trend", lambda r: r.trend))):
            positions = [g * (n + 1) + i for i in range(n)]
            data = [np.maximum(values(r), 1e-12) for r in results]
            boxes = costs.boxplot(data, positions=positions, widths=0.7, patch_artist=True, manage_ticks=False)
            for box, r in zip(boxes["boxes"], results):
                box.set(facecolor=look[r.name][0], alpha=0.75)
            for median in boxes["medians"]:
                median.set(color="black")
        costs.set_xticks([(n - 1) / 2 + g * (n + 1) for g in range(2)], ["J_jump", "J_trend"])
        costs.set_yscale("log")
        costs.set_ylabel("mean cost per episode (rad²)")
        costs.set_title(f"handoff costs, {len(results[0].jump) if results else 0} episodes per method")
        handles = [Line2D([], [], color=color, ls=style, lw=2.5) for color, style in (look[r.name] for r in results)]
        names = [textwrap.fill(r.name, 44) for r in results]
        fig.legend(handles, names, loc="outside lower center", ncol=min(2, max(1, n)), frameon=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
    return path


@dataclass(frozen=True)
class RenderedEpisode:
    """A rendered episode: the GIF, the cycle after which each frame was taken, the frames that
    show a handoff (bordered in `bicpo_wbc.sim.render.HANDOFF_COLOR`), and the episode itself."""

    path: Path
    cycles: tuple[int, ...]
    handoff_frames: tuple[int, ...]
    result: EpisodeResult


def render_episode(
    method: Method,
    robot: str,
    *,
    delay: str,
    seed: int,
    path: Path,
    every: int = 2,
    size: tuple[int, int] = (480, 360),
    max_seconds: float | None = None,
) -> RenderedEpisode:
    """A GIF of the method's episode 0 of the set `seed` (the evaluation's, number for number),
    from the scene's first camera, one frame after every `every`-th control cycle and after the
    last, shown in real time; the last frame stays 2 s.

    Each frame is `size` (width, height) pixels of picture between a header (method,
    instruction) and a footer (time; the latest handoff: its number, cycle, delay k, J_jump and
    J_trend; on the last frame, whether the instruction succeeded). The frame that first shows
    a new chunk in control (handoff cycle in (previous frame's cycle, this frame's cycle]) is
    bordered in `bicpo_wbc.sim.render.HANDOFF_COLOR` and its footer drawn in it. Needs
    MUJOCO_GL=egl without a display.

    Raises:
        EvaluationError: every < 1.
        RenderError: no OpenGL context.
    """
    from bicpo_wbc.sim.render import Caption, SceneRenderer, caption_font, caption_frame, wrap_text, write_gif

    if every < 1:
        raise EvaluationError(f"every = {every}: expected at least 1")
    seconds = POLICY_SECONDS[robot] if max_seconds is None else max_seconds
    job = _EpisodeJob(Setting(method, delay), robot, seed, 0, seconds)
    bench = _bench(job)
    pictures, cycles = [], []
    try:
        with SceneRenderer(bench.scene, cameras=bench.scene.cameras[:1], width=size[0], height=size[1]) as renderer:

            def capture(cycle: int) -> None:
                if cycle % every == 0:
                    pictures.append(renderer.render(renderer.cameras[0]))
                    cycles.append(cycle)

            result = _run_job(job, bench, on_cycle=capture)
            if cycles[-1] != result.log.cycles - 1:
                pictures.append(renderer.render(renderer.cameras[0]))
                cycles.append(result.log.cycles - 1)
    finally:
        _workbench.cache_clear()
    period = bench.scene.robot.spec.control_period
    handoffs = list(result.log.handoffs)
    task = result.tasks[0]
    ok = result.success[0]
    header = (method.name, f'"{task.instruction}"')
    font = caption_font()
    header_lines = len(wrap_text(header, font, size[0]))
    delays = "k measured (wall clock)" if delay == "wallclock" else f"k from {{{delay}}}"
    frames, marked, seen = [], [], 0
    for j, cycle in enumerate(cycles):
        previous = cycles[j - 1] if j else -1
        new = [h for h in handoffs[seen:] if previous < h.cycle <= cycle]
        seen += len(new)
        clock = f"t = {(cycle + 1) * period:.2f} s, cycle {cycle}, {delays}"
        if j == len(cycles) - 1:
            clock = f"t = {(cycle + 1) * period:.2f} s: " + ("succeeded" if ok else f"not done within {seconds:g} s")
        if seen:
            h = handoffs[seen - 1]
            which = f"HANDOFF {seen}: new chunk from" if new else f"last handoff ({seen}):"
            lines = (f"{which} cycle {h.cycle}, k = {h.delay}",
                     f"J_jump = {h.jump:.1e} rad², J_trend = {h.trend:.1e} rad²")  # fmt: skip
        else:
            lines = ("no handoff yet",)
        if new:
            marked.append(j)
        caption = Caption(header, (clock, *lines), handoff=bool(new))
        frames.append(caption_frame(pictures[j], caption, header_lines=header_lines, footer_lines=3, font=font))
    frame_ms = int(round(1000 * every * period))
    durations = [frame_ms] * (len(frames) - 1) + [2000]
    write_gif(frames, path, durations)
    return RenderedEpisode(path, tuple(cycles), tuple(marked), result)


def _candidate_counts(text: str) -> tuple[int, ...]:
    """--best-of: comma-separated candidate counts, each >= 1; an argparse type."""
    import argparse

    try:
        counts = tuple(int(v) for v in text.split(","))
    except ValueError:
        counts = ()
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers >= 1")
    return counts


def _ik_overrides(text: str) -> tuple[tuple[str, object], ...]:
    """--ik: comma-separated NAME=VALUE fields of IKConfig (numbers as numbers, "none" as None);
    an argparse type."""
    import argparse

    overrides = []
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE[,NAME=VALUE...]")
        value = value.strip()
        try:
            parsed: object = None if value.lower() == "none" else float(value)
        except ValueError:
            parsed = value
        if isinstance(parsed, float) and parsed.is_integer() and "." not in value and "e" not in value.lower():
            parsed = int(parsed)
        overrides.append((name.strip(), parsed))
    return tuple(overrides)


def main(argv: list[str] | None = None) -> None:
    import argparse
    import json

    from bicpo_wbc.cli import positive_int
    from bicpo_wbc.run import parse_delay

    parser = argparse.ArgumentParser(
        prog="python -m bicpo_wbc.evaluate",
        description="Evaluate policy bundles under an execution strategy on a fixed episode set and print the "
        "table with its paired comparison (the first row against the others).",
    )  # fmt: skip
    parser.add_argument("--robot", default="panda", choices=sorted(POLICY_SECONDS), help="the suite (default panda)")
    parser.add_argument("--bundle", type=Path, action="append", required=True, help="a bundle folder; repeat for more")
    parser.add_argument("--best-of", default=(1,), type=_candidate_counts,
                        help="candidates per request, comma-separated: one row each (default 1: plain sampling)")
    parser.add_argument("--merge", default="replace", choices=sorted(MERGES), help="handoff merge (default replace)")
    parser.add_argument("--delay", default="3,4,5", type=parse_delay,
                        help="inference delay k: an int, a set '3,4,5' (default), or 'wallclock'")
    parser.add_argument("--episodes", default=10, type=positive_int, help="episodes per row (default 10)")
    parser.add_argument("--seeds", default="dev", choices=("dev", "test"),
                        help="the episode set (default dev, for choices; test for what is reported)")
    parser.add_argument("--ik", action="append", type=_ik_overrides, default=None,
                        help="IK fields NAME=VALUE[,...] for the policy rows, e.g. seed=command,stream_acceleration=0.5; "
                             "repeat for more rows (seed=setpoint,stream_acceleration=none maps from the setpoint "
                             "without the policies' stream bound)")
    parser.add_argument("--expert", action="store_true", help="add the scripted expert's row (the upper bound)")
    parser.add_argument("--workers", default=1, type=positive_int, help="processes that run the episodes (default 1)")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON here")
    args = parser.parse_args(argv)
    suffix = "" if args.merge == "replace" else f", {args.merge}"
    variants = args.ik or [()]
    methods = [Method(f"{b.name}{suffix}" + (f", best-of-{n}" if n > 1 else "")
                      + ("".join(f", {k}={v}" for k, v in ik) if len(variants) > 1 else ""),
                      b, args.merge, best_of=n, ik=ik)
               for b in args.bundle for n in args.best_of for ik in variants]  # fmt: skip
    for method in methods:  # bad overrides stop here, not in a worker
        try:
            method.ik_config(args.robot)
        except IKConfigError as exc:
            parser.error(str(exc))
    methods += [expert_method()] if args.expert else []
    single_threaded()
    settings = [Setting(m, args.delay) for m in methods]
    results = evaluate_settings(settings, args.robot, episodes=args.episodes, seed=seed_set(args.seeds),
                                workers=args.workers)  # fmt: skip
    print(f"{table(results)}\n\n{comparison_table(results)}".rstrip())
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(as_json(results), indent=2) + "\n")


if __name__ == "__main__":
    main()
