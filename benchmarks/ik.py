"""IK cost and tracking: daqp beside osqp in one run, per robot.

    python benchmarks/ik.py [--chunks 40] [--repeats 3] [--horizon 16] [--speed 0.25] [--against REV]

Chunks are reachable: the forward kinematics of a random walk of joint configurations that
starts at a random collision-free configuration near home and moves each joint by up to
`speed` v_max T per waypoint. Each chunk is mapped `repeats` times per solver; the figure for a
chunk is its fastest run (the machine is shared, the fastest run is the one least disturbed),
and the table gives the median over chunks, per chunk and per waypoint, with the osqp / daqp
ratio. Tracking: median and 95th percentile of the per-waypoint position and orientation
residuals, over all waypoints of all chunks (daqp). Stress: chunks whose targets lie 0.5 m below
the seed's end-effector poses (into the table, unreachable): every waypoint spends all its
iterations and collision avoidance is active; median time per chunk (daqp). Self-collision: the
same chunks mapped by daqp without the spec's self-collision groups (only the table and, on ALOHA,
the other arm), and the ratio of the full IK's time to that one's: what checking the robot's own
body costs. `--against REV`: the same chunks mapped by daqp with the QP's collision rows as
`controllers/collision_limit.py` computed them at the git commit REV ("base"), the ratio of its
time to the current one's, and whether every chunk's targets and reports came out the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import time

import numpy as np

import robots
from controllers.ik import ChunkIK, IKConfig
from controllers.safety import resolve_groups
from controllers.task_space import task_space_chunk
from robots.model import Robot


def without_self_collision(robot: Robot) -> Robot:
    """The robot with its spec's self-collision groups dropped (those named "... self ...")."""
    groups = tuple(g for g in robot.spec.collision_groups if "self" not in g.name)
    return Robot(dataclasses.replace(robot.spec, collision_groups=groups))


def reachable_chunks(ik: ChunkIK, rng: np.random.Generator, count: int, horizon: int, speed: float):
    """`count` (task-space chunk (H, d_a), seed (n,)) pairs from random walks that keep every
    checked pair 5 mm beyond the distance the QP keeps (min_distance + collision_margin)."""
    spec = ik.spec
    step = spec.velocity_max * spec.control_period
    width = spec.position_max - spec.position_min
    chunks = []
    while len(chunks) < count:
        seed = np.clip(spec.home + rng.uniform(-0.15, 0.15, spec.n) * width, spec.position_min, spec.position_max)
        walk = seed + np.cumsum(rng.uniform(-speed, speed, (horizon, spec.n)) * step, axis=0)
        walk = np.clip(walk, spec.position_min, spec.position_max)
        clearance = ik.config.min_distance + ik.config.collision_margin + 0.005
        if min(ik.collision_distance(q) for q in (seed, *walk)) < clearance:
            continue  # the walk must clear the distance that the QP keeps, by 5 mm
        chunks.append((task_space_chunk(ik.robot, walk), seed))
    return chunks


def stress_chunks(ik: ChunkIK, chunks):
    """The reachable chunks' seeds with every target 0.5 m below the seed's end-effector poses."""
    out = []
    for _, seed in chunks:
        chunk = task_space_chunk(ik.robot, np.tile(seed, (chunks[0][0].shape[0], 1)))
        for arm in ik.layout.arms:
            chunk[:, arm.position.start + 2] -= 0.5
        out.append((chunk, seed))
    return out


def with_baseline_collision_rows(ik: ChunkIK, commit: str) -> ChunkIK:
    """`ik` with its QP's collision limit replaced by `ActiveCollisionLimit` as it was at `commit`,
    on the same pairs and settings."""
    from rollout import _git_module  # benchmarks/rollout.py, beside this script

    module = _git_module(commit, ("controllers/collision_limit.py",), "baseline_collision_limit", {})
    config = ik.config
    ik._collision = module.ActiveCollisionLimit(
        ik.model, resolve_groups(ik.model, ik.spec), gain=config.collision_gain,
        minimum_distance=config.min_distance + config.collision_margin, detection_distance=config.detection_distance,
    )  # fmt: skip
    ik.checker = ik._collision.checker
    return ik


def _fastest(ik: ChunkIK, chunk: np.ndarray, seed: np.ndarray, repeats: int):
    best, result = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = ik.solve(chunk, seed)
        best = min(best, time.perf_counter() - start)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunks", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--speed", type=float, default=0.25)
    parser.add_argument("--against", default=None, metavar="REV", help="git commit of the collision rows to compare")
    args = parser.parse_args()
    print(f"machine: {platform.machine()} {platform.processor() or ''}, python {platform.python_version()}")
    print(f"chunks of H = {args.horizon}, joint steps up to {args.speed} v_max T; times: median over chunks")
    columns = ("daqp chunk", "daqp wp", "osqp chunk", "osqp wp", "osqp/daqp", "iter", "pos med", "pos p95",
               "rot med", "rot p95", "valid", "stress", "no-self", "self/no-self")  # fmt: skip
    widths = (11, 9, 11, 9, 10, 5, 9, 9, 9, 9, 6, 8, 9, 12)
    print(f"{'robot':6s} " + " ".join(f"{c:>{w}s}" for c, w in zip(columns, widths)))
    for name in robots.available_robots():
        robot = robots.load_robot(name)
        solvers = {"daqp": ChunkIK(robot, IKConfig(solver="daqp"))}
        if args.against:  # timed right after the current rows, chunk by chunk
            solvers["base"] = with_baseline_collision_rows(ChunkIK(robot, IKConfig(solver="daqp")), args.against)
        solvers["osqp"] = ChunkIK(robot, IKConfig(solver="osqp"))
        solvers["no-self"] = ChunkIK(without_self_collision(robot), IKConfig(solver="daqp"))
        chunks = reachable_chunks(solvers["daqp"], np.random.default_rng(0), args.chunks, args.horizon, args.speed)
        times = {solver: [] for solver in solvers}
        reports, valid, same = [], 0, 0
        for chunk, seed in chunks:
            results = {}
            for solver, ik in solvers.items():
                elapsed, results[solver] = _fastest(ik, chunk, seed, args.repeats)
                times[solver].append(elapsed)
            reports.extend(results["daqp"].reports)
            valid += results["daqp"].valid
            if "base" in results:
                same += np.array_equal(results["base"].targets, results["daqp"].targets) and (
                    results["base"].reports == results["daqp"].reports
                )
        daqp_t, osqp_t, no_self_t = (float(np.median(times[s])) for s in ("daqp", "osqp", "no-self"))
        stress = stress_chunks(solvers["daqp"], chunks)
        stress_t = float(np.median([_fastest(solvers["daqp"], c, s, args.repeats)[0] for c, s in stress]))
        position = np.array([r.position_residual for r in reports])
        orientation = np.array([r.orientation_residual for r in reports])
        iterations = np.mean([r.iterations for r in reports])
        h = args.horizon
        print(
            f"{name:6s} {daqp_t * 1e3:9.2f}ms {daqp_t / h * 1e6:7.0f}us "
            f"{osqp_t * 1e3:9.2f}ms {osqp_t / h * 1e6:7.0f}us "
            f"{osqp_t / daqp_t:9.1f}x {iterations:5.2f} {np.median(position) * 1e3:7.4f}mm "
            f"{np.percentile(position, 95) * 1e3:7.4f}mm {np.median(orientation) * 1e3:6.3f}mrad "
            f"{np.percentile(orientation, 95) * 1e3:6.3f}mrad {valid:3d}/{len(chunks)} {stress_t * 1e3:6.2f}ms "
            f"{no_self_t * 1e3:7.2f}ms {daqp_t / no_self_t:11.2f}x"
        )
        if args.against:
            base_t = float(np.median(times["base"]))
            stress_times = [[_fastest(solvers[s], c, q, args.repeats)[0] for s in ("daqp", "base")] for c, q in stress]
            stress_now, stress_base = np.median(stress_times, axis=0)
            print(f"{'':6s} base ({args.against}): {base_t * 1e3:.2f}ms per chunk, base / daqp {base_t / daqp_t:.3f}x; "
                  f"stress {stress_base * 1e3:.2f}ms against {stress_now * 1e3:.2f}ms, {stress_base / stress_now:.3f}x; "
                  f"the same targets and reports: {same}/{len(chunks)} chunks")


if __name__ == "__main__":
    main()
