"""The main job: run the method on a robot's task suite and compare it.

    python -m bicpo_wbc.run --robot panda

loads the small trained policies that ship with the package (or, with --train, builds them with
the project's own commands), runs a set of fixed-seed episodes of the robot's task suite in the
asynchronous executor with inference delay, and prints success rate, J_jump and J_trend of the
chosen policy beside the same policy without its continuation stage and beside the naive
flow-matching host, and last the scripted expert that made the demonstrations, on the same
episodes and delays, as the upper bound; beside them the seam ratio, the share of catastrophic
handoffs and the costs of the successful episodes, and under the table the chosen policy paired
against every other row (success difference, McNemar test, cost ratios). It writes the table
(Markdown and JSON), a plot of handoff traces and cost distributions, and with --render a GIF of
one episode, to --out. --workers N runs the episodes in N processes, with the same numbers as one.

The module imports only the standard library at its top: `--help` and bad values answer at
once, and torch, MuJoCo and Pinocchio load when the run starts.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering on a CPU; must precede mujoco

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from importlib import resources  # noqa: E402
from pathlib import Path  # noqa: E402

from bicpo_wbc.cli import non_negative_int, positive_int  # noqa: E402

#: Policy kinds the main job runs, and the bundles of its comparison rows per kind.
POLICIES = ("bicpo", "flow-matching", "rtc", "legato")
_ROWS = {
    "bicpo": [("BICPO-VLA", "bicpo"), ("BICPO-VLA without continuation stage", "bicpo-imitation")],
    "rtc": [("RTC", "rtc"), ("RTC without guidance (its host)", "flow-matching")],
    "legato": [("Legato", "legato")],
    "flow-matching": [],
}
_NAIVE = ("flow matching, naive async", "flow-matching")
#: Episodes per method when --episodes is not given: as many as fit in 10 minutes on a 2-core CPU
#: (an ALOHA episode runs 25 s of 20 ms cycles with two arms' IK, a Panda one 20 s of 50 ms).
DEFAULT_EPISODES = {"panda": 30, "aloha": 10}


def available_robots() -> tuple[str, ...]:
    """The robots `robots.available_robots()` names (its folders with a robot.toml), found
    without importing `robots`, whose models import MuJoCo and Pinocchio."""
    spec = importlib.util.find_spec("robots")
    folders = [Path(p) for p in spec.submodule_search_locations] if spec is not None else []
    return tuple(sorted(toml.parent.name for folder in folders for toml in folder.glob("*/robot.toml")))


def default_workers() -> int:
    """--workers when not given: 2 where this process may use two cores and the 1-minute load
    average leaves one of them free, else 1. On a machine busy with other jobs a second worker
    gets no more CPU time (the scheduler shares it among sessions, not processes) and only adds
    its start-up (docs/BENCHMARKS.md); the numbers are the same either way."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    return 2 if cores >= 2 and load <= cores - 1 else 1


def parse_delay(text: str) -> str:
    """"4" (fixed k), "3,4,5" (k drawn from the set each request), or "wallclock"; an argparse
    type (raises ArgumentTypeError)."""
    if text == "wallclock":
        return text
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected an int, a comma-separated set of ints, or 'wallclock'"
        ) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: delays must be >= 1")
    return ",".join(str(v) for v in values)


def shipped_bundles(robot: str) -> Path:
    """The folder of the bundles that ship with the package for `robot`."""
    return Path(str(resources.files("bicpo_wbc") / "checkpoints" / robot))


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m bicpo_wbc.run",
        description="Run BICPO-VLA (or a host policy) on a robot's task suite with inference delay and "
        "compare success rate and handoff costs.",
    )
    parser.add_argument("--robot", default="panda", choices=available_robots(), help="robot (default panda)")
    parser.add_argument("--policy", default="bicpo", choices=POLICIES, help="policy (default bicpo)")
    parser.add_argument(
        "--delay", default="3,4,5", type=parse_delay,
        help="inference delay k in control cycles: an int, a set '3,4,5' (default), or 'wallclock'",
    )  # fmt: skip
    parser.add_argument(
        "--episodes", default=None, type=positive_int,
        help="episodes per method (default: as many as fit in 10 minutes here, 30 on the Panda, 10 on ALOHA)",
    )  # fmt: skip
    parser.add_argument(
        "--seed", default=0, type=non_negative_int,
        help="seed of the episode set (default 0: the dev set of bicpo_wbc.evaluate.SEED_SETS)",
    )  # fmt: skip
    parser.add_argument("--out", default="bicpo_run", help="output folder (default ./bicpo_run)")
    parser.add_argument(
        "--workers", default=default_workers(), type=positive_int,
        help="processes that run the episodes, torch on one thread each; the numbers do not depend on it "
        f"(default {default_workers()} now: 2 where a second core is free, else 1)",
    )  # fmt: skip
    parser.add_argument(
        "--render", action="store_true",
        help="also write episode.gif: the chosen policy's first episode, 480x360, instruction and handoffs marked",
    )  # fmt: skip
    parser.add_argument(
        "--train", action="store_true", help="build the policies from scratch (demonstrations, imitation, warm-up, DPO)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the main job; a bad value exits with argparse's usage line and status 2."""
    args = _parser().parse_args(argv)
    from bicpo_wbc.runtime.bundle import BundleError

    try:
        episodes = args.episodes or DEFAULT_EPISODES.get(args.robot, DEFAULT_EPISODES["panda"])
        return _run(
            args.robot, args.policy, args.delay, episodes, args.seed, Path(args.out), args.render, args.train,
            args.workers,
        )  # fmt: skip
    except BundleError as exc:  # a missing, corrupt or mismatched checkpoint
        print(f"error: {exc}", file=sys.stderr)
        return 1


def _run(
    robot: str, policy: str, delay: str, episodes: int, seed: int, out: Path, render: bool, train: bool, workers: int
) -> int:  # fmt: skip
    from bicpo_wbc.evaluate import (
        Method, Setting, as_json, comparison_table, evaluate_settings, expert_method, plot_handoffs, render_episode,
        single_threaded, table,
    )  # fmt: skip

    single_threaded()
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    if train:
        from bicpo_wbc.pipeline import build_all

        bundles = build_all(robot, out / "train", seed=seed)
    else:
        bundles = shipped_bundles(robot)
    rows = _ROWS[policy] + [_NAIVE]
    if policy == "bicpo" and not (bundles / "bicpo" / "bundle.json").is_file():
        # DPO found no preference pairs for this robot (its report says why): say so in the row
        rows[0] = ("BICPO-VLA (no DPO: no valid preference pairs, see bicpo/preference.json)", "bicpo-warmup")
    methods = [Method(name, bundles / folder) for name, folder in rows] + [expert_method()]
    settings = [Setting(method, delay) for method in methods]
    results = evaluate_settings(settings, robot, episodes=episodes, seed=seed, workers=workers)
    markdown = f"{table(results)}\n\n{comparison_table(results)}"
    print(markdown)
    (out / "results.md").write_text(
        f"# {robot}: {policy} with delay {delay}, {episodes} episodes, seed {seed}\n\n{markdown}\n"
    )
    (out / "results.json").write_text(json.dumps(as_json(results), indent=2) + "\n")
    plot_handoffs(results, out / "handoffs.png")
    written = ["results.md", "results.json", "handoffs.png"]
    if render:
        render_episode(methods[0], robot, delay=delay, seed=seed, path=out / "episode.gif")
        written.append("episode.gif")
    print(f"wrote {', '.join(written)} to {out} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
