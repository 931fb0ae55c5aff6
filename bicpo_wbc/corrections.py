"""Correction episodes: the expert takes over from the states a trained policy leads to.

A policy trained on the experts' demonstrations sees at run time states the demonstrations never
visit (its own small errors compound, chunk after chunk), and from there nothing tells it how to
come back. A correction episode shows it: the policy drives the first `takeover` requests, then
the scripted expert, which replans from the current scene and handoff state at every request
(`bicpo_wbc.sim.experts`), takes over and finishes the task. The recorded episode keeps the
policy's cycles as history and marks the expert's first action (`Episode.labelled_from`), so that
training pairs target only the expert's chunks (`build_pairs`). Aggregated with the
demonstrations, each set is one round of DAgger-style data aggregation with the expert as the
labeller; `bicpo_wbc.pipeline` runs several rounds, each driven by a policy trained on the
earlier ones (`record_corrections(first=...)` keeps their scenes apart).

Only handoff-aligned policies (BICPO-VLA) drive correction episodes: the expert's chunks start
at the handoff cycle, and one executor run has one alignment.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable

import numpy as np

from bicpo_wbc.data import Episode, generate_episodes
from bicpo_wbc.episode_store import EpisodeStore
from bicpo_wbc.episodes import EXPERT_SECONDS, run_episode
from bicpo_wbc.errors import BicpoError
from bicpo_wbc.runtime.bundle import Bundle, load_bundle
from bicpo_wbc.runtime.executor import ChunkRequest, RandomDelay
from bicpo_wbc.runtime.source import PolicySource, bundle_source, policy_ik_config
from bicpo_wbc.sim import make_scene, sample_task, scene_observer
from bicpo_wbc.sim.experts import make_expert
from controllers.ik import ChunkIK


class CorrectionError(BicpoError, ValueError):
    """A bundle that cannot drive correction episodes, or a bad takeover."""


class TakeoverSource:
    """A chunk source that asks the policy for the first `takeover` requests and the expert after.

    Attributes:
        labelled_from: the cycle the expert's first chunk takes control (r + k of its first
            request), or None while the policy still drives.
    """

    alignment = "handoff"

    def __init__(self, policy: PolicySource, expert_factory, takeover: int):
        if takeover < 1:
            raise CorrectionError(f"takeover = {takeover}: the policy must drive at least one request")
        self._policy, self._expert_factory, self._takeover = policy, expert_factory, takeover
        self._requests = 0
        self._expert = None
        self.labelled_from: int | None = None

    def __call__(self, request: ChunkRequest) -> np.ndarray:
        self._requests += 1
        if self._requests <= self._takeover:
            return self._policy(request)
        if self._expert is None:
            self._expert = self._expert_factory()
            self.labelled_from = request.cycle + request.delay
        return self._expert(request)


@functools.cache
def _bundle(path: str, robot: str) -> Bundle:
    return load_bundle(Path(path), robot=robot)


def correction_episode(bundle_path: str | Path, seed: int, takeover: int, suite: str = "panda") -> Episode | None:
    """One correction episode: the scene reset with `seed` and the instruction it draws (as a
    demonstration of that seed), the policy of the bundle at `bundle_path` driving the first
    `takeover` requests, delays k drawn from the bundle layout's delays.

    Returns the recorded Episode (success: the expert finished the task), or None when the
    episode ended before the expert took over.

    Raises:
        CorrectionError: the bundle's policy is not handoff-aligned.
    """
    bundle = _bundle(str(bundle_path), suite)
    if bundle.layout.alignment != "handoff":
        raise CorrectionError(f"{bundle_path}: a {bundle.layout.alignment!r}-aligned policy; corrections need 'handoff'")
    scene = make_scene(suite)
    rng = np.random.default_rng(seed)
    scene.reset(rng)
    task = sample_task(scene, rng)
    sources: list[TakeoverSource] = []

    def factory(scene, task, rng):
        policy = bundle_source(bundle, scene_observer(scene), scene.robot, task.instruction, seed=seed)
        sources.append(TakeoverSource(policy, lambda: make_expert(scene, task), takeover))
        return sources[-1]

    mapper = ChunkIK(scene.robot, policy_ik_config(suite), table=scene.table).mapper(
        bundle.layout.action_space, accept_infeasible=True
    )
    delays = RandomDelay(bundle.layout.delays, np.random.default_rng([seed, 1]))
    result = run_episode(scene, task, factory, mapper, delays, bundle.layout.stride, EXPERT_SECONDS[suite], rng,
                         record=True, seed=seed)  # fmt: skip
    start = sources[0].labelled_from
    if start is None or start >= result.episodes[0].length:
        return None
    return dataclasses.replace(result.episodes[0], labelled_from=start)


#: Scene seeds of correction episodes start here, apart from the demonstrations' (seed * 1_000_003 + i).
CORRECTION_SEED_OFFSET = 500_000


@dataclasses.dataclass(frozen=True)
class CorrectionJob:
    """One correction episode to record (`correction_episode`'s arguments), picklable and
    keyed by `bicpo_wbc.episode_store`."""

    bundle: str
    seed: int
    takeover: int
    suite: str

    def stored_as(self, digest: Callable[[str | Path], str]) -> dict:
        """The episode as the store keys it: the driving bundle as `digest(path)`."""
        return {"correction": {"bundle": digest(self.bundle), "seed": self.seed, "takeover": self.takeover,
                               "suite": self.suite}}  # fmt: skip


def _correction(job: CorrectionJob) -> Episode | None:
    return correction_episode(job.bundle, job.seed, job.takeover, job.suite)


def record_corrections(
    bundle_path: str | Path,
    count: int,
    *,
    seed: int,
    max_takeover: int,
    workers: int,
    suite: str = "panda",
    first: int = 0,
    store: EpisodeStore | None = None,
) -> list[Episode]:
    """`count` correction episodes in fresh scenes, the takeover request drawn uniformly from
    1..max_takeover; returns the ones the expert finished (successful, labelled).

    first: index of the first scene, so that a later round of corrections (driven by a policy
    trained on the earlier rounds) records scenes the earlier rounds did not.
    store: where each finished episode is kept as it arrives; a round interrupted and run
    again loads those instead of recording them anew (the takeovers are drawn before any
    episode runs, so the round's episodes are the same either way)."""
    if max_takeover < 1 or first < 0:
        raise CorrectionError(f"max_takeover = {max_takeover}, first = {first}: expected >= 1 and >= 0")
    rng = np.random.default_rng([seed, 2, first])
    base = CORRECTION_SEED_OFFSET + seed * 1_000_003 + first
    jobs = [CorrectionJob(str(bundle_path), base + i, int(rng.integers(1, max_takeover + 1)), suite) for i in range(count)]
    episodes = generate_episodes(_correction, jobs, workers=workers, store=store)
    return [e for e in episodes if e is not None and e.success]
