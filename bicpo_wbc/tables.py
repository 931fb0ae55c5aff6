"""The paper's tables: fixed-seed evaluations of the shipped bundles, written into docs/RESULTS.md.

    python -m bicpo_wbc.tables

runs all five tables on the shipped bundles (1 handoff quality, 2 delay robustness, 3 chains,
4 ablations on the Panda suite; 5 handoff quality on the ALOHA suite) and writes each to
docs/RESULTS.md between its own markers, so the file's other sections stay, with the plots next
to it. `--robot`, `--bundles`, `--aloha-bundles`, `--episodes`, `--seeds dev|test` (the named
episode sets of `bicpo_wbc.evaluate.SEED_SETS`: dev for choices, test, the default, for the
reported tables) and `--tables 1,4` select; `--sampling-steps 1` runs every BICPO-VLA bundle
with the paper's two expert evaluations instead of the Euler steps its config names;
`--workers 2` runs the episodes in two processes (the numbers do not depend on it); `--store
DIR` keeps every finished episode there, so an interrupted run resumes and a row that two tables
share runs once (`bicpo_wbc.episode_store`).

Each row is a `bicpo_wbc.evaluate.Method` run by `bicpo_wbc.evaluate.evaluate_settings`; the
tables and the paired comparisons under them are that library's (`table`, `comparison_table`).
"""

from __future__ import annotations

import functools
from pathlib import Path

from bicpo_wbc.cli import positive_int
from bicpo_wbc.episode_store import EpisodeStore
from bicpo_wbc.evaluate import (
    POLICY_SECONDS,
    EvaluationError,
    Method,
    Setting,
    comparison_table,
    evaluate_settings,
    plot_handoffs,
    seed_set,
    single_threaded,
    table,
    variant_comparison_table,
)

#: A row is (name, bundle folder[, merge[, best_of]]) (`bicpo_wbc.evaluate.Method`); these are
#: the merge and the candidates per request of a row that does not name them.
ROW_DEFAULTS = ("replace", 1)
#: Table 1 rows. Rows whose bundle was not built are reported so.
HANDOFF_ROWS = (
    ("BICPO-VLA (DPO)", "bicpo", "replace"),
    ("BICPO-VLA (warm-up, no DPO)", "bicpo-warmup", "replace"),
    ("BICPO-VLA (chosen-only SFT)", "bicpo-sft", "replace"),
    ("BICPO-VLA (imitation only)", "bicpo-imitation", "replace"),
    ("BICPO-VLA (imitation only), best-of-4", "bicpo-imitation", "replace", 4),
    ("flow matching, naive async", "flow-matching", "replace"),
    ("flow matching, overlap blend 0.3/0.7", "flow-matching", "blend"),
    ("flow matching, temporal ensembling", "flow-matching", "ensemble"),
    ("flow matching (chosen-only SFT)", "flow-matching-sft", "replace"),
    ("flow matching (continuity DPO)", "flow-matching-dpo", "replace"),
    ("flow matching, best-of-4", "flow-matching", "replace", 4),
    ("RTC", "rtc", "replace"),
    ("RTC (chosen-only SFT)", "rtc-sft", "replace"),
    ("RTC (continuity DPO)", "rtc-dpo", "replace"),
    ("Legato", "legato", "replace"),
    ("Legato (chosen-only SFT)", "legato-sft", "replace"),
    ("Legato (continuity DPO)", "legato-dpo", "replace"),
    ("training-time RTC", "training-rtc", "replace"),
    ("training-time RTC (chosen-only SFT)", "training-rtc-sft", "replace"),
    ("training-time RTC (continuity DPO)", "training-rtc-dpo", "replace"),
)
#: Tables 1 and 5 trace each base policy beside its continuity-DPO version.
TRACE_PAIRS = (
    ("BICPO-VLA (warm-up, no DPO)", "BICPO-VLA (DPO)"),
    ("flow matching, naive async", "flow matching (continuity DPO)"),
    ("RTC", "RTC (continuity DPO)"),
    ("Legato", "Legato (continuity DPO)"),
    ("training-time RTC", "training-time RTC (continuity DPO)"),
)
#: Tables 1 and 5 pair each preference stage's rows (DPO and chosen-only SFT) against the
#: reference it started from, (reference row, stage row); the first row is paired against the others.
PREFERENCE_PAIRS = TRACE_PAIRS + (
    ("BICPO-VLA (warm-up, no DPO)", "BICPO-VLA (chosen-only SFT)"),
    ("flow matching, naive async", "flow matching (chosen-only SFT)"),
    ("RTC", "RTC (chosen-only SFT)"),
    ("Legato", "Legato (chosen-only SFT)"),
    ("training-time RTC", "training-time RTC (chosen-only SFT)"),
)
#: Table 2 and 3 rows: BICPO-VLA and each host, as deployed.
DELAY_ROWS = (("BICPO-VLA (DPO)", "bicpo"), ("flow matching, naive async", "flow-matching"), ("RTC", "rtc"),
              ("Legato", "legato"), ("training-time RTC", "training-rtc"))  # fmt: skip
#: Table 4 rows: the ablation variants of `bicpo_wbc.pipeline.ABLATIONS`, trained at one budget.
ABLATION_ROWS = (
    ("Full (instruction at visual query)", "ablation-full"),
    ("w/o Haar", "ablation-no-haar"),
    ("w/o BICPO (warm-up, no DPO)", "ablation-no-bicpo"),
    ("w/o instruction routing", "ablation-no-routing"),
    ("instruction at query fusion", "ablation-query-fusion"),
    ("instruction at memory fusion", "ablation-memory-fusion"),
)
#: What each table is, for its heading.
TABLE_TITLES = {
    1: "Handoff quality, k drawn from {3, 4, 5}",
    2: "Delay robustness",
    3: "Chains of five instructions (CALVIN protocol)",
    4: "Ablations, chains of five instructions",
    5: "The bimanual ALOHA suite: handoff quality, k drawn from {3, 4, 5}",
}


def _methods(bundles: Path, rows, sampling_steps: int | None) -> tuple[list[Method], list[str]]:
    present, missing = [], []
    for row in rows:
        name, folder, merge, best_of = (*row, *ROW_DEFAULTS[len(row) - 2 :])
        if (bundles / folder / "bundle.json").is_file():
            present.append(Method(name, bundles / folder, merge, sampling_steps, best_of=best_of))
        else:
            missing.append(f"{name} ({folder})")
    return present, missing


def run_table(
    number: int,
    robot: str,
    bundles: Path,
    *,
    episodes: int,
    seeds: str,
    figures: Path,
    sampling_steps: int | None = None,
    workers: int = 1,
    store: EpisodeStore | None = None,
) -> str:
    """The Markdown of one table (see TABLE_TITLES; table 5 is table 1 on the robot given, the
    ALOHA suite from `main`) on the named episode set `seeds` ("dev" or "test", SEED_SETS),
    under its heading and with the command that reproduces it, and below it the first row
    paired against every other row of its delay (`comparison_table`; in tables 1 and 5 the rows
    of a preference stage are instead paired against their reference, PREFERENCE_PAIRS).
    `sampling_steps` overrides the BICPO-VLA bundles' own (`Method`); `workers` processes run
    the episodes (`evaluate_settings`: the numbers do not depend on it); `store` keeps the
    finished episodes, so that an interrupted table resumes and rows shared with another table
    run once."""
    if number not in TABLE_TITLES:
        raise EvaluationError(f"table {number}: known tables are {sorted(TABLE_TITLES)}")
    seed = seed_set(seeds)
    bundle_flag = "--aloha-bundles" if number == 5 else "--bundles"
    shown = bundles.resolve().relative_to(Path.cwd()) if bundles.resolve().is_relative_to(Path.cwd()) else bundles
    command = f"python -m bicpo_wbc.tables --tables {number} {bundle_flag} {shown} --episodes {episodes} --seeds {seeds}"
    if number != 5:
        command += f" --robot {robot}"
    if sampling_steps is not None:
        command += f" --sampling-steps {sampling_steps}"
    which = "dev (for choices, not for reporting)" if seeds == "dev" else "test (reported, never tuned on)"
    parts = [f"### Table {number}. {TABLE_TITLES[number]}", f"Command: `{command}`",
             f"Episodes: the {which} set, seeds ({seed}, 0..{episodes - 1})."]  # fmt: skip
    run = functools.partial(evaluate_settings, robot=robot, episodes=episodes, seed=seed, workers=workers,
                            store=store)  # fmt: skip
    if number in (1, 5):
        methods, missing = _methods(bundles, HANDOFF_ROWS, sampling_steps)
        results = run([Setting(m, "random") for m in methods])
        figure = plot_handoffs(results, figures / f"{robot}_handoffs.png", pairs=TRACE_PAIRS)
        parts.append(table(results))
        stage_rows = {variant for _, variant in PREFERENCE_PAIRS}
        parts.append(comparison_table(results, rows=[j for j, r in enumerate(results) if r.name not in stage_rows]))
        parts.append(variant_comparison_table(results, PREFERENCE_PAIRS))
        if missing:
            parts.append("Not built for this run: " + "; ".join(missing) + ".")
        parts.append(f"![handoff traces and cost distributions]({figure.name})")
    elif number == 2:
        methods, _ = _methods(bundles, DELAY_ROWS, sampling_steps)
        delays = ("3", "4", "5", "random")
        results = run([Setting(m, d) for m in methods for d in delays])
        parts.append(table(results))
        parts += [comparison_table(results, reference=j) for j in range(len(delays))]
    else:
        methods, missing = _methods(bundles, DELAY_ROWS if number == 3 else ABLATION_ROWS, sampling_steps)
        results = run([Setting(m, "random", chain_length=5) for m in methods])
        parts.append(table(results, chains=True))
        parts.append(comparison_table(results))
        if missing:
            parts.append("Not built for this run: " + "; ".join(missing) + ".")
    return "\n\n".join(p for p in parts if p)


def write_section(path: Path, key: str, markdown: str) -> None:
    """Put `markdown` between this key's markers in `path`, keeping the rest of the file."""
    start, end = f"<!-- evaluate:{key}:start -->", f"<!-- evaluate:{key}:end -->"
    text = path.read_text() if path.is_file() else "# Results\n"
    block = f"{start}\n{markdown}\n{end}"
    if start in text and end in text:
        text = text[: text.index(start)] + block + text[text.index(end) + len(end) :]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


def main(argv: list[str] | None = None) -> None:
    import argparse
    import datetime
    import platform

    packaged = Path(__file__).parent / "checkpoints"
    parser = argparse.ArgumentParser(
        prog="python -m bicpo_wbc.tables",
        description="Fixed-seed evaluation tables into docs/RESULTS.md: 1-4 on --robot, 5 on the ALOHA suite.",
    )
    parser.add_argument("--robot", default="panda", choices=sorted(POLICY_SECONDS), help="the suite of tables 1-4")
    parser.add_argument("--bundles", type=Path, default=None, help="bundles of tables 1-4 (default: the shipped ones)")
    parser.add_argument("--aloha-bundles", type=Path, default=packaged / "aloha", help="bundles of table 5")
    parser.add_argument("--episodes", type=positive_int, default=60, help="paired episodes a row (default 60)")
    parser.add_argument(
        "--seeds", default="test", choices=("dev", "test"),
        help="the episode set: dev for every choice of hyperparameter, test (default) for the reported tables",
    )  # fmt: skip
    parser.add_argument("--tables", default="1,2,3,4,5", help="comma-separated table numbers, 1 to 5")
    parser.add_argument("--results", type=Path, default=Path("docs/RESULTS.md"))
    parser.add_argument(
        "--sampling-steps", type=positive_int, default=None,
        help="Euler steps of every BICPO-VLA bundle instead of its own (1: the paper's two expert evaluations)",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=positive_int, default=1,
        help="processes that run the episodes, torch on one thread each (default 1; the numbers do not depend on it)",
    )  # fmt: skip
    parser.add_argument(
        "--store", type=Path, default=None, metavar="DIR",
        help="keep every finished episode in DIR and reuse it (resumes an interrupted run; the key covers the "
        "bundle's files and the code, so an edit of either runs the episode again)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:
        tables = [int(t) for t in args.tables.split(",")]
        if not set(tables) <= set(TABLE_TITLES):
            raise ValueError
    except ValueError:
        parser.error(f"--tables {args.tables!r}: expected comma-separated numbers from 1 to 5")
    bundles = args.bundles or packaged / args.robot
    single_threaded()
    stamp = f"{datetime.date.today()}, {platform.machine()} CPU, {args.episodes} episodes per row, {args.seeds} seeds"
    for number in tables:
        robot, folder = ("aloha", args.aloha_bundles) if number == 5 else (args.robot, bundles)
        markdown = run_table(
            number, robot, folder, episodes=args.episodes, seeds=args.seeds, figures=args.results.parent,
            sampling_steps=args.sampling_steps, workers=args.workers,
            store=None if args.store is None else EpisodeStore(args.store),
        )  # fmt: skip
        write_section(args.results, f"{robot}:table{number}", f"{markdown}\n\n{stamp}")
        print(markdown, flush=True)


if __name__ == "__main__":
    main()
