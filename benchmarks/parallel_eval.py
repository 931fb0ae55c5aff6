"""The main job's start-up and its episodes in one process against two, side by side.

    OMP_NUM_THREADS=1 python benchmarks/parallel_eval.py [--episodes 4] [--rounds 2] [--old-rev 4a3271e]

Start-up: the wall time of `python -m bicpo_wbc.run --help` (median of --repeats runs) and the
total import time `python -X importtime` reports for it, beside the same for the command line
of --old-rev (its bicpo_wbc/run.py, run from a temporary file against the current packages).
Episodes: the main job on the Panda (`--robot panda --episodes E`, its three rows) with
--workers 1 and --workers 2, alternating for --rounds rounds (so that a change in the machine's
other load falls on both), the median wall time of each and their ratio, and whether every run
wrote the same results.json.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _seconds(command: list[str], env: dict) -> float:
    start = time.perf_counter()
    subprocess.run(command, cwd=ROOT, env=env, check=True, capture_output=True)
    return time.perf_counter() - start


def _import_seconds(command: list[str], env: dict) -> float:
    """The sum of the top-level cumulative times of `python -X importtime`, s."""
    done = subprocess.run([command[0], "-X", "importtime", *command[1:]], cwd=ROOT, env=env, check=True,
                          capture_output=True, text=True)  # fmt: skip
    total = 0
    for line in done.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            _, cumulative, name = line.split("|")
            if cumulative.strip().isdigit() and not name.startswith("  "):
                total += int(cumulative)
    return total / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4, help="episodes per row of the main job")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each --help command")
    parser.add_argument("--rounds", type=int, default=2, help="alternating runs of the main job per worker count")
    parser.add_argument("--old-rev", default="4a3271e", help="git revision whose bicpo_wbc/run.py is the old one")
    args = parser.parse_args()
    if min(args.episodes, args.repeats, args.rounds) < 1:
        parser.error("--episodes, --repeats and --rounds must be at least 1")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}")
    old_source = subprocess.run(["git", "show", f"{args.old_rev}:bicpo_wbc/run.py"], cwd=ROOT, check=True,
                                capture_output=True, text=True).stdout  # fmt: skip
    with tempfile.TemporaryDirectory() as folder:
        old_run = Path(folder) / "old_run.py"
        old_run.write_text(old_source)
        commands = {
            f"old ({args.old_rev})": [sys.executable, str(old_run), "--help"],
            "new": [sys.executable, "-m", "bicpo_wbc.run", "--help"],
        }
        walls = {k: statistics.median(_seconds(c, env) for _ in range(args.repeats)) for k, c in commands.items()}
        imports = {k: _import_seconds(c, env) for k, c in commands.items()}
    old, new = commands
    print("start-up, python -m bicpo_wbc.run --help:")
    for key in commands:
        print(f"  {key:16s} wall {walls[key]:6.2f} s   -X importtime total {imports[key]:6.2f} s")
    print(f"  old / new: wall {walls[old] / walls[new]:.1f}x, imports {imports[old] / imports[new]:.1f}x", flush=True)

    results, seconds = set(), {1: [], 2: []}
    with tempfile.TemporaryDirectory() as folder:
        for run in range(args.rounds):
            for workers in (1, 2):
                out = Path(folder) / f"workers-{workers}-{run}"
                command = [sys.executable, "-m", "bicpo_wbc.run", "--robot", "panda", "--episodes", str(args.episodes),
                           "--workers", str(workers), "--out", str(out)]  # fmt: skip
                seconds[workers].append(_seconds(command, env))
                results.add((out / "results.json").read_text())
                print(f"  round {run + 1}, --workers {workers}: {seconds[workers][-1]:6.1f} s, "
                      f"load average {os.getloadavg()[0]:.1f}", flush=True)  # fmt: skip
    one, two = statistics.median(seconds[1]), statistics.median(seconds[2])
    print(f"main job, panda, {args.episodes} episodes x 3 rows, median of {args.rounds}:")
    print(f"  --workers 1: {one:6.1f} s   --workers 2: {two:6.1f} s   workers 1 / workers 2: {one / two:.2f}x")
    print(f"  identical results.json in every run: {len(results) == 1}")


if __name__ == "__main__":
    main()
