"""BICPO-VLA training, this tree against a git revision of its training code: throughput, loss
curves from one seed, and the peak memory of the imitation entry on a dataset of full size.

    python benchmarks/training.py data --out /tmp/demos --episodes 40 [--copies 1] [--cycles 137]
    OMP_NUM_THREADS=1 python benchmarks/training.py throughput --data /tmp/demos --against REV [--compile]
    OMP_NUM_THREADS=1 python benchmarks/training.py curve --data /tmp/demos --against REV --steps 2000 \
        [--compile] [--parallel] [--log-dir DIR]
    OMP_NUM_THREADS=1 python benchmarks/training.py curve --data /tmp/demos --eager-vs-compiled --steps 2000 \
        [--parallel] [--log-dir DIR]
    OMP_NUM_THREADS=1 python benchmarks/training.py memory --data /tmp/full [--against REV] --steps 300

`data` records episodes in the Panda scene: the servo executes a smooth joint motion (a random
phase, amplitude and frequency per episode and joint) under an instruction of the suite, and
`--copies` repeats the recorded episodes to reach a dataset's size without simulating it all
(pair building and memory depend on the number of cycles, not on their variety).

"The old code" is the packages as they were at revision REV (whose training code is
`TRAINING_FILES`; the modules those import have moved since, so the whole packages are taken,
and REV must read the dataset that this tree writes). Each measurement runs in its own process
(`PYTHONPATH` the tree's copy), old and new alternating, on the pipeline's BICPO-VLA settings (`ModelSize()`, proprio
"position_pose", history dropout 0.3, batch 64, lr 1e-3):

- throughput: samples per second (of wall time and of the process's CPU time) of `Trainer.fit`
  (batch assembly, forward, backward, AdamW) over `--steps` steps after 3 untimed ones,
  `--rounds` rounds each; the ratio of the medians. `--compile` adds this tree with its networks
  compiled (`bicpo_wbc.train.imitation.compile_networks`) to each round; its 3 untimed steps
  hold the compilation, whose time it prints (the first round's compiles, later ones read
  inductor's disk cache).
- curve: the logged training losses (means over 50 steps) of `--steps` steps from one seed, old
  against new, and new against new from another seed (the size of noise); `--compile` trains
  the new runs compiled, `--parallel` runs the three at once. `--eager-vs-compiled` instead
  trains this tree eager and compiled from seed 0 (no `--against`), at once with `--parallel`;
  `--log-dir DIR` makes each run append its records to DIR/<run>/log.jsonl as it goes.
- memory: peak RSS of `bicpo_wbc.train.imitation.train` (load, normalizer, pairs, split,
  `--steps` imitation steps with validation) in a fresh process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent

#: The training code an old revision contributes (the rest of the tree is the current one).
TRAINING_FILES = (
    "bicpo_wbc/runtime/features.py",
    "bicpo_wbc/train/batches.py",
    "bicpo_wbc/train/imitation.py",
    "policies/trainer.py",
    "policies/encoders.py",
    "policies/flow_matching.py",
    "policies/legato.py",
    "policies/bicpo_vla",
)
_PACKAGES = ("robots", "controllers", "policies", "bicpo_wbc")


# ------------------------------------------------------------------------------------ the trees


def revision_tree(revision: str, dest: Path) -> Path:
    """The packages of `_PACKAGES` as of `revision` (`git archive`) in `dest`."""
    listed = subprocess.run(["git", "ls-tree", "-r", "--name-only", revision, "--", *TRAINING_FILES], cwd=REPO,
                            check=True, capture_output=True, text=True).stdout.split()  # fmt: skip
    if not listed:
        raise SystemExit(f"revision {revision!r} holds none of {TRAINING_FILES}")
    dest.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", revision, *_PACKAGES], cwd=REPO, check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)
    return dest


def run_worker(tree: Path, task: dict, timeout: float | None = None) -> dict:
    """Run `task` in a fresh process importing the packages of `tree`; its JSON result."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "_worker", json.dumps(task)], env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
    if done.returncode != 0:
        raise SystemExit(f"worker failed ({tree}):\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------- the data


def record_dataset(out: Path, episodes: int, copies: int, cycles: int, seed: int = 0) -> Path:
    """Record `episodes` smooth-motion episodes of `cycles` cycles in the Panda scene and write
    each `copies` times (episodes * copies in all) to `out`."""
    from bicpo_wbc.data import Episode, write_dataset
    from bicpo_wbc.sim import make_scene, sample_task
    from bicpo_wbc.sim.observations import observe
    from controllers.task_space import task_space_chunk

    scene = make_scene("panda")
    spec, recorded = scene.robot.spec, []
    for e in range(episodes):
        rng = np.random.default_rng([seed, e])
        scene.reset(rng)
        instruction = sample_task(scene, rng).instruction
        amplitude, frequency = rng.uniform(0.05, 0.2, 7), rng.uniform(0.1, 0.4, 7)
        phase, gripper = rng.uniform(0, 2 * np.pi, 7), rng.uniform(0.0, 0.04)
        rows = {k: [] for k in ("state", "objects", "q", "v", "a", "command", "action")}
        for t in range(cycles):
            obs, servo = observe(scene), scene.servo
            rows["state"].append(np.r_[obs.q, obs.v])
            rows["objects"].append(obs.objects.reshape(-1))
            for name in ("q", "v", "a", "command"):
                rows[name].append(getattr(servo.state, name))
            u = spec.home.copy()
            u[:7] += amplitude * np.sin(frequency * t + phase)
            u[7] = gripper
            servo.execute(u)
            rows["action"].append(u)
        action = np.array(rows["action"])
        recorded.append(Episode(
            instruction=instruction, state=np.array(rows["state"], dtype=np.float32),
            objects=np.array(rows["objects"], dtype=np.float32), action=action,
            task_action=task_space_chunk(scene.robot, action), servo_q=np.array(rows["q"]),
            servo_v=np.array(rows["v"]), servo_a=np.array(rows["a"]), servo_command=np.array(rows["command"]),
            success=True, seed=e,
        ))  # fmt: skip
    return write_dataset(out, recorded * copies, robot="panda", fps=1.0 / spec.control_period)


# ---------------------------------------------------------------------------------- the worker


def _setup(task: dict):
    """Pairs (train, validation), a fresh policy and the pair count, as the pipeline's
    BICPO-VLA imitation stage builds them."""
    import torch

    import robots
    from bicpo_wbc.data import load_dataset
    from bicpo_wbc.sim.observations import MAX_OBJECTS
    from bicpo_wbc.train.batches import build_pairs, with_handoff_normalized
    from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer

    try:
        from bicpo_wbc.runtime.features import PairLayout
        from bicpo_wbc.train.batches import dataset_normalizer
    except ImportError:  # a revision before bicpo_wbc.runtime: the layout and normalizer lived in batches
        from bicpo_wbc.train.batches import Normalizer, PairLayout

        dataset_normalizer = Normalizer.from_dataset
    torch.set_num_threads(1)
    dataset = load_dataset(task["data"])
    robot = robots.load_robot(dataset.robot)
    layout = PairLayout(alignment="handoff", proprio="position_pose")
    tokenizer = suite_tokenizer(dataset.robot)
    normalizer = dataset_normalizer(dataset, layout.action_space, MAX_OBJECTS)
    raw = build_pairs(dataset, robot, tokenizer, normalizer, layout, n_objects=MAX_OBJECTS)
    pairs, _ = with_handoff_normalized(raw, normalizer)
    train, val = pairs.split(0.1, task["seed"])
    torch.manual_seed(task["seed"])
    return train, val, make_policy("bicpo", robot, layout, tokenizer, ModelSize()), len(pairs)


def _worker(task: dict) -> dict:
    from policies.trainer import Trainer, TrainerConfig

    def config(steps: int, **kw) -> TrainerConfig:
        return TrainerConfig(steps=steps, lr=1e-3, seed=task["seed"], progress=False, **kw)

    if task["kind"] == "memory":
        from bicpo_wbc.train.imitation import train

        start = time.perf_counter()
        with tempfile.TemporaryDirectory() as out:
            train("bicpo", "panda", Path(task["data"]), Path(out), steps=task["steps"], warmup_steps=0, lr=1e-3,
                  proprio="position_pose", history_dropout=0.3, progress=False)  # fmt: skip
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return {"peak_rss_mb": peak_mb, "seconds": time.perf_counter() - start}
    train, val, policy, count = _setup(task)
    if task.get("compile"):
        from bicpo_wbc.train.imitation import compile_networks

        if not compile_networks(policy):
            raise SystemExit("torch.compile is unavailable here")
    sampler = train.sampler(0.3)
    if task["kind"] == "throughput":
        start, cpu = time.perf_counter(), time.process_time()
        Trainer(policy, sampler, None, config(3)).fit()  # the untimed steps (and the compilation)
        warmup = {"warmup_s": time.perf_counter() - start, "warmup_cpu_s": time.process_time() - cpu}
        start, cpu = time.perf_counter(), time.process_time()
        Trainer(policy, sampler, None, config(task["steps"], log_every=task["steps"])).fit()
        samples = 64 * task["steps"]
        return {"samples_per_s": samples / (time.perf_counter() - start),
                "samples_per_cpu_s": samples / (time.process_time() - cpu), "pairs": count, **warmup}  # fmt: skip
    history = Trainer(policy, sampler, val.batches(64), config(task["steps"], log_every=50, val_every=task["steps"],
                      checkpoint_every=task["steps"], out_dir=task.get("log_dir"))).fit()  # fmt: skip
    return {
        "loss": [r["loss"] for r in history if "loss" in r],
        "val_loss": [r["val_loss"] for r in history if "val_loss" in r],
        "pairs": count,
    }


# ---------------------------------------------------------------------------------- the parent


def _trees(against: str, scratch: Path) -> dict[str, Path]:
    return {"old": revision_tree(against, scratch / "old"), "new": REPO}


def throughput(data: Path, against: str, steps: int, rounds: int, compiled: bool = False) -> dict[str, dict]:
    """Samples per second of wall time and of the process's CPU time (less moved by other
    jobs on a shared machine), old and new (and new compiled) alternating, `rounds` each;
    prints and returns them."""
    runs = {"old": "old", "new": "new", **({"new, compiled": "new"} if compiled else {})}
    rates: dict[str, dict[str, list[float]]] = {k: {name: [] for name in runs} for k in ("wall", "cpu")}
    warmups: dict[str, list[tuple[float, float]]] = {name: [] for name in runs}
    with tempfile.TemporaryDirectory() as scratch:
        trees = _trees(against, Path(scratch))
        for _ in range(rounds):
            for name, tree in runs.items():
                task = {"kind": "throughput", "data": str(data), "seed": 0, "steps": steps, "compile": name != tree}
                result = run_worker(trees[tree], task)
                rates["wall"][name].append(result["samples_per_s"])
                rates["cpu"][name].append(result["samples_per_cpu_s"])
                warmups[name].append((result["warmup_s"], result["warmup_cpu_s"]))
    print(f"training throughput, batch 64, {steps} steps x {rounds} rounds, {result['pairs']} pairs "
          f"(old = training code of {against}):")  # fmt: skip
    for clock, per_tree in rates.items():
        for name, values in per_tree.items():
            listed = ", ".join(f"{r:.0f}" for r in values)
            print(f"  {name}, samples per {clock} s: {listed} (median {np.median(values):.0f})")
        for name in runs:
            if name == "old":
                continue
            old, new = per_tree["old"], per_tree[name]
            rounds_text = ", ".join(f"{n / o:.2f}x" for o, n in zip(old, new))
            print(f"  {name} / old ({clock}): {np.median(new) / np.median(old):.2f}x (per round: {rounds_text})")
    for name, times in warmups.items():
        listed = ", ".join(f"{w:.1f} s ({c:.1f} s CPU)" for w, c in times)
        print(f"  {name}, the 3 untimed steps (with any compilation) per round: {listed}")
    return {"rates": rates, "warmups": warmups}


def curve(data: Path, against: str | None, steps: int, compiled: bool = False, parallel: bool = False,
          log_dir: Path | None = None) -> None:
    """Loss curves of `--steps` steps, one after another or (`parallel`) at once, printed side by
    side against the first: with `against`, old and new from seed 0 and new from seed 1 (new
    compiled with `compiled`); without, this tree eager and compiled from seed 0."""
    from concurrent.futures import ThreadPoolExecutor

    with tempfile.TemporaryDirectory() as scratch:
        if against is not None:
            trees = _trees(against, Path(scratch))
            jobs = {"old, seed 0": (trees["old"], 0, False), "new, seed 0": (trees["new"], 0, compiled),
                    "new, seed 1": (trees["new"], 1, compiled)}  # fmt: skip
        else:
            jobs = {"eager, seed 0": (REPO, 0, False), "compiled, seed 0": (REPO, 0, True)}
        tasks = {}
        for label, (tree, seed, c) in jobs.items():
            task = {"kind": "curve", "data": str(data), "seed": seed, "steps": steps, "compile": c}
            if log_dir is not None:
                task["log_dir"] = str(log_dir / label.replace(", ", "_").replace(" ", "_"))
            tasks[label] = (tree, task)
        with ThreadPoolExecutor(max_workers=len(tasks) if parallel else 1) as pool:
            futures = {label: pool.submit(run_worker, *args) for label, args in tasks.items()}
            runs = {label: future.result() for label, future in futures.items()}
    losses = {label: np.array(run["loss"]) for label, run in runs.items()}
    first, reference = next(iter(losses.items()))
    pairs = next(iter(runs.values()))["pairs"]
    print(f"loss curves, {steps} steps, logged every 50 ({pairs} pairs"
          f"{f', old = {against}' if against else ''}{', new compiled' if compiled else ''}):")  # fmt: skip
    print(f"{'step':>6s} " + " ".join(f"{k:>16s}" for k in runs))
    for i in list(range(0, len(reference), max(1, len(reference) // 10))) + [len(reference) - 1]:
        print(f"{50 * (i + 1):6d} " + " ".join(f"{v[i]:16.4f}" for v in losses.values()))
    tail = slice(len(reference) // 2, None)
    for label, values in list(losses.items())[1:]:
        gap = np.abs(values - reference)
        print(f"  mean |{label} - {first}|: {gap.mean():.4f}, last half {gap[tail].mean():.4f}")
    print("  validation loss at the end: " + ", ".join(f"{k} {runs[k]['val_loss'][-1]:.4f}" for k in runs))


def memory(data: Path, against: str | None, steps: int) -> None:
    with tempfile.TemporaryDirectory() as scratch:
        trees = _trees(against, Path(scratch)) if against else {"new": REPO}
        for name, tree in trees.items():
            result = run_worker(tree, {"kind": "memory", "data": str(data), "seed": 0, "steps": steps})
            print(f"{name}: peak RSS {result['peak_rss_mb']:.0f} MB, {result['seconds']:.0f} s "
                  f"({data}, {steps} imitation steps)")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("data")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--copies", type=int, default=1)
    p.add_argument("--cycles", type=int, default=137)
    for name in ("throughput", "curve", "memory"):
        p = sub.add_parser(name)
        p.add_argument("--data", type=Path, required=True)
        p.add_argument("--against", required=name == "throughput", default=None)
        p.add_argument("--steps", type=int, default={"throughput": 30, "curve": 2000, "memory": 300}[name])
        if name == "throughput":
            p.add_argument("--rounds", type=int, default=3)
        if name in ("throughput", "curve"):
            p.add_argument("--compile", action="store_true", help="the new tree's networks compiled as well")
        if name == "curve":
            p.add_argument("--parallel", action="store_true", help="the runs at once")
            p.add_argument("--eager-vs-compiled", action="store_true", help="this tree eager against compiled")
            p.add_argument("--log-dir", type=Path, default=None, help="each run's log.jsonl under DIR/<run>/")
    p = sub.add_parser("_worker")
    p.add_argument("task")
    args = parser.parse_args()
    if args.command == "_worker":
        print(json.dumps(_worker(json.loads(args.task))))
        return
    print(f"machine: {platform.machine()}, python {platform.python_version()}, {os.cpu_count()} cores")
    if args.command == "data":
        path = record_dataset(args.out, args.episodes, args.copies, args.cycles)
        print(f"wrote {args.episodes * args.copies} episodes of {args.cycles} cycles to {path}")
    elif args.command == "throughput":
        throughput(args.data, args.against, args.steps, args.rounds, args.compile)
    elif args.command == "curve":
        if (args.against is None) != args.eager_vs_compiled:
            parser.error("curve takes either --against REV or --eager-vs-compiled")
        curve(args.data, args.against, args.steps, args.compile, args.parallel, args.log_dir)
    else:
        memory(args.data, args.against, args.steps)


if __name__ == "__main__":
    main()
