"""Latency per request of best-of-N selection against plain sampling, on the same recorded requests.

    OMP_NUM_THREADS=1 python benchmarks/best_of.py [--robot panda] [--bundles DIR] [--kinds bicpo,flow-matching]
        [--candidates 4,8] [--episodes 2] [--seconds 4]

For each bundle, the plain source runs `--episodes` episodes of the dev set (`bicpo_wbc.evaluate`:
episode i seeded (0, i)) for `--seconds` of simulated time each, in the executor with k drawn from
{3, 4, 5}; every request and every observation it made are recorded. Then each variant (plain,
best-of-N for each N) gets a fresh source with the same seed, observing the recorded observations
in order, and answers every recorded request; the variants take turns request by request, so that
a change of the machine's load falls on all of them alike. A request's time is the source's call
plus the executor's mapping of the returned chunk (`ChunkIK.mapper`, as the evaluation maps it):
for plain sampling one sample and one mapping, for best-of-N one batch of N samples, N scored
mappings and the executor's one. Printed per variant: the median wall and CPU time per request,
their ratios to plain sampling, and the mean J_jump and J_cont (eq:preference_cost) of the
executed a_0 on these requests (open loop: every variant answers the plain run's requests).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch

from bicpo_wbc.episodes import run_episode
from bicpo_wbc.evaluate import SEED_SETS, delay_schedule
from bicpo_wbc.runtime.bundle import load_bundle
from bicpo_wbc.runtime.costs import continuation_costs
from bicpo_wbc.runtime.selection import BestOfSource
from bicpo_wbc.runtime.source import bundle_source, policy_ik_config
from bicpo_wbc.sim import make_scene, sample_task, scene_observer
from controllers.ik import ChunkIK


class _Recording:
    """A chunk source that keeps each request it answers."""

    def __init__(self, source, requests: list):
        self.source, self.requests, self.alignment = source, requests, source.alignment

    def __call__(self, request):
        self.requests.append(request)
        return self.source(request)


def record(bundle, robot: str, episodes: int, seconds: float) -> list[tuple[str, list, list]]:
    """(instruction, requests, observations) of each episode the plain source ran."""
    scene = make_scene(robot)
    ik = ChunkIK(scene.robot, policy_ik_config(robot), table=scene.table)
    mapper = ik.mapper(bundle.layout.action_space, accept_infeasible=True)
    recorded = []
    for i in range(episodes):
        rng = np.random.default_rng([SEED_SETS["dev"], i])
        scene.reset(rng)
        task = sample_task(scene, rng)
        requests, observations = [], []

        def factory(scene, task, rng, requests=requests, observations=observations, seed=i):
            observe_scene = scene_observer(scene)

            def observe():
                observations.append(observe_scene())
                return observations[-1]

            return _Recording(bundle_source(bundle, observe, scene.robot, task.instruction, seed=seed), requests)

        delay = delay_schedule("3,4,5", np.random.default_rng([SEED_SETS["dev"], i, 1]))
        run_episode(scene, task, factory, mapper, delay, bundle.layout.stride, seconds, rng)
        assert len(observations) == len(requests)  # one observation per request
        recorded.append((task.instruction, requests, observations))
    return recorded


def replay(bundle, robot: str, recorded, candidates: tuple[int, ...]) -> dict[int, dict[str, list[float]]]:
    """Per variant (1: plain sampling), per request: wall and CPU seconds, J_jump and J_cont."""
    scene = make_scene(robot)
    ik = ChunkIK(scene.robot, policy_ik_config(robot), table=scene.table)
    mapper = ik.mapper(bundle.layout.action_space, accept_infeasible=True)
    scales = scene.robot.spec.channel_scales
    variants = (1, *candidates)
    out = {n: {"wall": [], "cpu": [], "jump": [], "cont": []} for n in variants}
    for i, (instruction, requests, observations) in enumerate(recorded):
        sources = {}
        for n in variants:
            replayed = iter(observations)
            extra = {} if n == 1 else {"source_class": BestOfSource, "ik": ik, "candidates": n}
            sources[n] = bundle_source(bundle, lambda it=replayed: next(it), scene.robot, instruction, seed=i, **extra)
        for r, request in enumerate(requests):
            skip = request.delay if bundle.layout.alignment == "request" else 0
            order = variants[r % len(variants) :] + variants[: r % len(variants)]
            for n in order:
                wall, cpu = time.perf_counter(), time.process_time()
                chunk = sources[n](request)
                targets, _ = mapper(chunk[skip:], request.handoff.handoff.q, request.handoff.handoff.command)
                out[n]["wall"].append(time.perf_counter() - wall)
                out[n]["cpu"].append(time.process_time() - cpu)
                costs = continuation_costs(targets[0], request.outgoing, scales)
                out[n]["jump"].append(float(costs.jump))
                out[n]["cont"].append(float(costs.total))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="panda", choices=("panda", "aloha"))
    parser.add_argument("--bundles", type=Path, default=None, help="default: the shipped bundles of --robot")
    parser.add_argument("--kinds", default="bicpo,flow-matching", help="bundle folders, comma-separated")
    parser.add_argument("--candidates", default="4,8", help="N of the best-of-N variants, comma-separated")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=4.0, help="simulated time of each recorded episode, s")
    args = parser.parse_args()
    torch.set_num_threads(1)
    bundles = args.bundles or Path(__file__).resolve().parent.parent / "bicpo_wbc" / "checkpoints" / args.robot
    candidates = tuple(int(n) for n in args.candidates.split(","))
    print(f"machine: {platform.machine()}, torch {torch.__version__}, threads {torch.get_num_threads()}")
    print("| bundle | variant | requests | wall per request | CPU per request | wall / plain | CPU / plain | "
          "J_jump | J_cont |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in args.kinds.split(","):
        bundle = load_bundle(bundles / kind, robot=args.robot)
        times = replay(bundle, args.robot, record(bundle, args.robot, args.episodes, args.seconds), candidates)
        plain = {k: float(np.median(times[1][k])) for k in ("wall", "cpu")}
        for n, t in times.items():
            wall, cpu = float(np.median(t["wall"])), float(np.median(t["cpu"]))
            name = "plain" if n == 1 else f"best-of-{n}"
            print(f"| {kind} | {name} | {len(t['wall'])} | {wall * 1e3:.1f} ms | {cpu * 1e3:.1f} ms | "
                  f"{wall / plain['wall']:.2f}x | {cpu / plain['cpu']:.2f}x | {np.mean(t['jump']):.2e} | "
                  f"{np.mean(t['cont']):.2e} |")  # fmt: skip


if __name__ == "__main__":
    main()
