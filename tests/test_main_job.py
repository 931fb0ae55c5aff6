"""The main job's command line, and the evaluation's statistics and Markdown."""

import subprocess
import sys

import numpy as np
import pytest

from bicpo_wbc.evaluate import MethodResult, mean_interval, table, wilson_interval, write_section
from bicpo_wbc.run import main, parse_delay


def _run(*args):
    return subprocess.run([sys.executable, "-m", "bicpo_wbc.run", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--robot", "ur5"], "--robot 'ur5': available robots: aloha, panda"),
        (["--policy", "act"], "--policy 'act': expected one of bicpo, flow-matching, rtc, legato"),
        (["--delay", "soon"], "--delay 'soon': expected an int, a comma-separated set of ints, or 'wallclock'"),
        (["--delay", "0"], "--delay '0': delays must be >= 1"),
        (["--episodes", "-3"], "--episodes -3: must be >= 1"),
        (["--seed", "x"], "--seed 'x': expected an integer"),
        (["--workers", "0"], "--workers 0: must be >= 1"),
        (["--workers", "2.5"], "--workers '2.5': expected an integer"),
    ],
)
def test_bad_values_give_one_line_and_a_nonzero_exit(args, message):
    done = _run(*args)
    assert done.returncode == 2
    assert done.stderr.strip() == f"error: {message}"
    assert "Traceback" not in done.stderr


def test_help_documents_every_flag():
    done = _run("--help")
    assert done.returncode == 0
    for flag in ("--robot", "--policy", "--delay", "--episodes", "--seed", "--out", "--workers", "--render", "--train"):
        assert flag in done.stdout


def test_the_command_line_loads_no_heavy_module_before_the_run():
    heavy = ("torch", "mujoco", "pinocchio", "mink", "scipy", "matplotlib", "robots", "bicpo_wbc.sim")
    code = (
        "import sys\n"
        "import bicpo_wbc.run as run\n"
        "run._parser().format_help()\n"
        "assert run.main(['--robot', 'ur5']) == 2\n"
        f"print(sorted(m for m in {heavy!r} if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_the_robots_listed_without_importing_them_are_the_shipped_ones():
    import robots
    from bicpo_wbc.run import available_robots

    assert available_robots() == robots.available_robots() and "panda" in available_robots()


def test_a_missing_checkpoint_names_the_file(tmp_path, monkeypatch, capsys):
    import bicpo_wbc.run as run

    monkeypatch.setattr(run, "shipped_bundles", lambda robot: tmp_path / "nothing" / robot)
    assert main(["--robot", "panda", "--episodes", "1", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "bundle.json: missing" in err and str(tmp_path) in err


@pytest.mark.parametrize(("cores", "load", "expected"), [(2, 0.3, 2), (2, 1.0, 2), (2, 1.4, 1), (1, 0.0, 1), (16, 3.0, 2)])
def test_the_default_workers_use_a_second_core_only_where_one_is_free(monkeypatch, cores, load, expected):
    import bicpo_wbc.run as run

    monkeypatch.setattr(run.os, "sched_getaffinity", lambda pid: set(range(cores)), raising=False)
    monkeypatch.setattr(run.os, "getloadavg", lambda: (load, load, load), raising=False)
    assert run.default_workers() == expected


def test_delay_values():
    assert parse_delay("4") == "4"
    assert parse_delay("3, 4,5") == "3,4,5"
    assert parse_delay("wallclock") == "wallclock"


def test_intervals_by_hand():
    low, high = wilson_interval(8, 10)
    assert low == pytest.approx(0.4902, abs=1e-4) and high == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    mean, half = mean_interval([1.0, 2.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(1.96 * 1.0 / np.sqrt(3))


def test_tables_and_sections(tmp_path):
    r = MethodResult("m", "random", success=[[True], [False]], depth=[1, 0], jump=[1e-3, 3e-3], trend=[1e-4, 1e-4])
    text = table([r])
    assert "| m | random | 2 | 50% (9%-91%) | 2.00e-03" in text
    chains = table([r], chains=True)
    assert "| m | random | 50% | 0% | 0% | 0% | 0% | 0.50" in chains
    assert "raised" not in text
    r.policy_errors = ["TypeError: bad call", "TypeError: bad call"]
    assert table([r]).endswith("\n\nm (k = random): 2 requests raised in the policy and were skipped (first: TypeError: bad call)")
    assert table([r], chains=True).count("2 requests raised") == 1
    path = tmp_path / "RESULTS.md"
    path.write_text("# Results\n\nhand-written\n")
    write_section(path, "panda:1", "first")
    write_section(path, "panda:1", "second")
    content = path.read_text()
    assert "hand-written" in content and "second" in content and "first" not in content


@pytest.mark.parametrize(("folder", "override", "expected"), [("bicpo", None, 2), ("bicpo", 1, 1), ("rtc", 1, None)])
def test_a_methods_sampling_steps_replace_the_bicpo_bundles_own(monkeypatch, folder, override, expected):
    from types import SimpleNamespace

    import bicpo_wbc.evaluate as evaluate
    from bicpo_wbc.run import shipped_bundles

    seen = []

    def fake_episode(scene, task, factory, *args, **kwargs):
        config = factory(scene, task, None).policy.config
        seen.append(getattr(config, "sampling_steps", None))
        return SimpleNamespace(success=(True,), depth=1, jump=0.0, trend=0.0, log=SimpleNamespace(events=[]))

    monkeypatch.setattr(evaluate, "run_episode", fake_episode)
    method = evaluate.Method(folder, shipped_bundles("panda") / folder, sampling_steps=override)
    evaluate.evaluate_method(method, "panda", episodes=2, progress=False)
    assert seen == [expected, expected]


def test_the_main_job_runs_on_the_shipped_panda_policies(tmp_path, capsys):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert main(["--robot", "panda", "--episodes", "1", "--workers", "2", "--out", str(tmp_path)]) == 0
        assert torch.get_num_threads() == 1  # results must not depend on the machine's core count
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    for row in ("BICPO-VLA", "BICPO-VLA without continuation stage", "flow matching, naive async"):
        assert f"| {row} | 3,4,5 | 1 |" in out
    assert {p.name for p in tmp_path.iterdir()} >= {"results.md", "results.json", "handoffs.png"}
