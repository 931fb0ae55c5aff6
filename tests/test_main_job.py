"""The main job's command line, and the evaluation's statistics and Markdown."""

import subprocess
import sys

import numpy as np
import pytest

from bicpo_wbc.evaluate import (
    MethodResult,
    as_json,
    comparison_table,
    table,
    variant_comparison_table,
    wilson_interval,
)
from bicpo_wbc.run import main, parse_delay


def _run(*args):
    return subprocess.run([sys.executable, "-m", "bicpo_wbc.run", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--robot", "ur5"], "argument --robot: invalid choice: 'ur5'"),
        (["--policy", "act"], "argument --policy: invalid choice: 'act'"),
        (["--delay", "soon"], "argument --delay: 'soon': expected an int, a comma-separated set of ints, or 'wallclock'"),
        (["--delay", "0"], "argument --delay: '0': delays must be >= 1"),
        (["--episodes", "-3"], "argument --episodes: '-3': expected an integer >= 1"),
        (["--seed", "x"], "argument --seed: 'x': expected an integer >= 0"),
        (["--workers", "0"], "argument --workers: '0': expected an integer >= 1"),
        (["--workers", "2.5"], "argument --workers: '2.5': expected an integer >= 1"),
    ],
)
def test_bad_values_give_argparses_usage_line_and_exit_2(args, message):
    done = _run(*args)
    assert done.returncode == 2
    usage, error = done.stderr.strip().splitlines()[0], done.stderr.strip().splitlines()[-1]
    assert usage.startswith("usage: python -m bicpo_wbc.run")
    assert error.startswith(f"python -m bicpo_wbc.run: error: {message}")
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
        "try:\n    run.main(['--robot', 'ur5'])\nexcept SystemExit as exit_:\n    assert exit_.code == 2\n"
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


def _result(name="m", scale=1.0, success=((True,), (False,))):
    """A two-episode row: episode 0 with handoffs of J_jump 1e-3 and 3e-3, episode 1 with one of 0.08."""
    jumps = [scale * np.array([1e-3, 3e-3]), scale * np.array([0.08])]
    return MethodResult(
        name, "random", success=[list(s) for s in success], depth=[int(s[0]) for s in success],
        jump=[float(np.mean(j)) for j in jumps], trend=[1e-4, 1e-4], handoff_jump=jumps,
        handoff_trend=[np.array([1e-4, 1e-4]), np.array([1e-4])], seam=[np.array([1.0, 3.0]), np.array([np.nan])],
        handoff_lag=[np.array([0.0, 2e-3]), np.array([0.07])],
    )  # fmt: skip


def test_tables():
    r = _result()
    text = table([r])
    header = text.splitlines()[0]
    for column in ("SR (95% CI)", "J_jump (rad²) [95% CI]", "J_trend (rad²) [95% CI]", "seam ratio mean (median)",
                   "J_jump > 0.05", "setpoint lag (rad²), mean (> 0.05)", "J_jump, successes"):  # fmt: skip
        assert f"| {column} |" in header
    # J_jump per handoff (0.001 + 0.003 + 0.08) / 3; bootstrap over the two episodes: 2e-3 to 8e-2;
    # seam ratio 2 (median 2) over the handoffs where it is defined; 1 of 3 handoffs above 0.05;
    # setpoint lag (0 + 0.002 + 0.07) / 3 = 2.4e-2, one above 0.05; the successful episode's J_jump 2e-3
    assert "| m | random | 2 | 50% (9%-91%) | 2.80e-02 [2.0e-03, 8.0e-02] | 1.00e-04 [1.0e-04, 1.0e-04] | " \
           "2.00 (2.00) | 33.3% (1/3) | 2.4e-02 (1) | 2.00e-03 |" in text  # fmt: skip
    chains = table([r], chains=True)
    assert "| m | random | 50% | 0% | 0% | 0% | 0% | 0.50 [0.00, 1.00] | 2.80e-02" in chains
    assert "raised" not in text
    r.policy_errors = ["TypeError: bad call", "TypeError: bad call"]
    assert table([r]).endswith("\n\nm (k = random): 2 requests raised in the policy and were skipped (first: TypeError: bad call)")
    assert table([r], chains=True).count("2 requests raised") == 1


def test_the_comparison_under_a_table_pairs_the_first_row_with_the_others():
    results = [_result("BICPO-VLA", 0.5), _result("host", success=((False,), (False,))), _result("same")]
    text = comparison_table(results)
    assert "Paired against BICPO-VLA (k = random), on the same 2 episodes" in text
    # BICPO-VLA won the host's failed episode 0 (McNemar p = 1 on one discordant pair) at half the J_jump
    assert "| host | +50% [+0%, +100%] | 1.000 (0, 1) | 0.50 [0.50, 0.50] | 1.00 [1.00, 1.00] |" in text
    assert "| same | +0% [+0%, +0%] | 1.000 (0, 0) | 0.50 [0.50, 0.50] |" in text
    rows = as_json(results)
    assert "paired" not in rows[0]
    assert rows[1]["paired"] == {
        "reference": "BICPO-VLA", "episodes": 2, "success_difference": [0.5, 0.0, 1.0], "discordant": [0, 1],
        "mcnemar_p": 1.0, "jump_ratio": [0.5, 0.5, 0.5], "trend_ratio": [1.0, 1.0, 1.0],
    }  # fmt: skip
    assert rows[1]["j_jump"] == pytest.approx([0.028, 0.002, 0.08])
    assert rows[1]["successes"] == {"episodes": 0, "j_jump": None, "j_trend": None}  # no success: null
    assert (rows[0]["catastrophic_handoffs"], rows[0]["handoffs"], rows[0]["seam_ratio_median"]) == (0, 3, 2.0)
    other_episodes = _result("other")
    other_episodes.seed = 1000
    from bicpo_wbc.stats import StatsError

    with pytest.raises(StatsError, match="episode seeds differ"):
        comparison_table([results[0], other_episodes])


def test_a_preference_stages_rows_are_paired_against_the_reference_they_started_from():
    results = [_result("BICPO-VLA", 0.5), _result("host", success=((False,), (False,))), _result("host DPO", 0.5),
               _result("other DPO")]  # fmt: skip
    text = variant_comparison_table(results, [("host", "host DPO"), ("missing", "other DPO")])
    assert "Each variant paired against its base row, on the same 2 episodes" in text
    assert "variant minus base, ratios variant over base" in text
    # the DPO row won the host's failed episode 0 at half its J_jump; the pair with a missing base is left out
    assert "| host DPO (k = random) against host | +50% [+0%, +100%] | 1.000 (0, 1) | 0.50 [0.50, 0.50] |" in text
    assert "other DPO" not in text
    assert variant_comparison_table(results, [("missing", "host DPO")]) == ""
    # the first row's comparison can leave the stage rows to that table
    only_host = comparison_table(results, rows=[1])
    assert "| host |" in only_host and "| host DPO |" not in only_host and "| other DPO |" not in only_host


@pytest.mark.parametrize(("folder", "override", "expected"), [("bicpo", None, 2), ("bicpo", 1, 1), ("rtc", 1, None)])
def test_a_methods_sampling_steps_replace_the_bicpo_bundles_own(monkeypatch, folder, override, expected):
    from types import SimpleNamespace

    import bicpo_wbc.evaluate as evaluate
    from bicpo_wbc.run import shipped_bundles

    seen = []

    def fake_episode(scene, task, factory, *args, **kwargs):
        config = factory(scene, task, None).policy.config
        seen.append(getattr(config, "sampling_steps", None))
        log = SimpleNamespace(events=[], handoffs=[], commands=[])
        return SimpleNamespace(success=(True,), depth=1, jump=0.0, trend=0.0, log=log)

    monkeypatch.setattr(evaluate, "run_episode", fake_episode)
    method = evaluate.Method(folder, shipped_bundles("panda") / folder, sampling_steps=override)
    evaluate.evaluate_method(method, "panda", episodes=2, progress=False)
    assert seen == [expected, expected]


@pytest.mark.slow
def test_the_main_job_runs_on_the_shipped_panda_policies(tmp_path, capsys):
    import json

    import torch
    from PIL import Image

    from bicpo_wbc.evaluate import EXPERT_ROW

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert main(["--robot", "panda", "--episodes", "1", "--workers", "2", "--out", str(tmp_path)]) == 0
        assert torch.get_num_threads() == 1  # results must not depend on the machine's core count
    finally:
        torch.set_num_threads(threads)
    out = capsys.readouterr().out
    main_table = out.split("Paired against")[0]
    rows = [line.split(" | ")[0].lstrip("| ") for line in main_table.splitlines() if line.startswith("| ")][1:]
    assert rows == ["BICPO-VLA", "BICPO-VLA without continuation stage", "flow matching, naive async", EXPERT_ROW]
    for row in rows:
        assert f"| {row} | 3,4,5 | 1 |" in out
    for column in ("J_jump (rad²) [95% CI]", "seam ratio mean (median)", "J_jump > 0.05", "J_jump, successes"):
        assert f"| {column} |" in out
    assert "Paired against BICPO-VLA (k = 3,4,5), on the same 1 episodes" in out
    for row in rows[1:]:
        assert f"\n| {row} | " in out.split("Paired against")[1]
    assert f"| {EXPERT_ROW} | 3,4,5 | 1 | 100% " in out  # the upper bound solves the episode
    assert {p.name for p in tmp_path.iterdir()} >= {"results.md", "results.json", "handoffs.png"}
    entries = json.loads((tmp_path / "results.json").read_text())
    assert [e["kind"] for e in entries] == ["policy", "policy", "policy", "expert"]
    assert entries[-1]["method"] == EXPERT_ROW and entries[-1]["success_rate"] == 1.0
    assert entries[-1]["j_jump"][0] > 0 and entries[-1]["j_trend"][0] > 0
    assert entries[-1]["seam_ratio_mean"] > 0 and entries[-1]["handoffs"] >= 1
    assert [e.get("paired", {}).get("reference") for e in entries] == [None] + ["BICPO-VLA"] * 3
    with Image.open(tmp_path / "handoffs.png") as plot:
        assert plot.size[0] >= 1000 and plot.size[1] >= 500


def test_a_method_is_a_policy_with_a_bundle_or_the_expert_without_one(tmp_path):
    from bicpo_wbc.evaluate import EXPERT_ROW, EvaluationError, Method, expert_method

    assert expert_method() == Method(EXPERT_ROW, None, kind="expert")
    with pytest.raises(EvaluationError, match="kind 'policy': bundle None, expected a bundle folder"):
        Method("m", None)
    with pytest.raises(EvaluationError, match="kind 'expert': bundle .*, expected no bundle"):
        Method("m", tmp_path, kind="expert")
    with pytest.raises(EvaluationError, match="kind 'oracle', expected 'policy' or 'expert'"):
        Method("m", tmp_path, kind="oracle")


def _ring(frame, top: int, width: int, height: int, border: int):
    """The pixels (m, 3) of the picture's outer ring, `border` wide, in an RGB frame array."""
    picture = frame[top : top + height, :width].astype(int)
    inner = np.ones((height, width), dtype=bool)
    inner[:border, :] = inner[-border:, :] = inner[:, :border] = inner[:, -border:] = False
    return picture[~inner]


def test_the_rendered_episode_is_the_evaluations_with_instruction_and_handoffs_marked(tmp_path):
    from PIL import Image

    from bicpo_wbc.evaluate import Setting, evaluate_settings, expert_method, render_episode
    from bicpo_wbc.sim.render import BORDER, HANDOFF_COLOR

    method, seconds = expert_method(), 2.5
    rendered = render_episode(method, "panda", delay="3,4,5", seed=0, path=tmp_path / "e.gif", max_seconds=seconds)
    evaluated = evaluate_settings([Setting(method, "3,4,5")], "panda", episodes=1, progress=False, max_seconds=seconds)
    handoffs = [(h.cycle, h.delay, h.jump, h.trend) for h in rendered.result.log.handoffs]
    assert handoffs == [(h.cycle, h.delay, h.jump, h.trend) for h in evaluated[0].results[0].log.handoffs]
    cycles = rendered.cycles
    assert cycles[:3] == (0, 2, 4) and cycles[-1] == rendered.result.log.cycles - 1
    expected = [j for j, c in enumerate(cycles) if any((cycles[j - 1] if j else -1) < h[0] <= c for h in handoffs)]
    assert rendered.handoff_frames == tuple(expected) and len(expected) == len(handoffs) >= 3
    with Image.open(rendered.path) as gif:
        assert gif.n_frames == len(cycles) > 1
        width, height = gif.size
        assert width >= 480 and height >= 360 + 2 * 20
        frames = []
        for j in range(gif.n_frames):
            gif.seek(j)
            frames.append(np.asarray(gif.convert("RGB")))
    marker = np.array(HANDOFF_COLOR)
    # the picture (480x360) lies below the header band: find its top as the first row of the
    # ring that is all marker color on a handoff frame
    first = frames[expected[0]]
    rows = np.flatnonzero((np.abs(first[:, :, :].astype(int) - marker).max(axis=2) <= 8).all(axis=1))
    top = int(rows[0])
    for j, frame in enumerate(frames):
        close = (np.abs(_ring(frame, top, 480, 360, BORDER) - marker).max(axis=1) <= 8).mean()
        assert close == 1.0 if j in expected else close < 0.01, (j, close)
        anywhere = (np.abs(frame.astype(int) - marker).max(axis=2) <= 8).sum()
        assert (anywhere > 0) == (j in expected), j
    # one header (method and instruction) on every frame, up to each frame's palette, with text in it
    assert all(np.abs(frame[:top].astype(int) - frames[0][:top]).max() <= 8 for frame in frames)
    assert len(np.unique(frames[0][:top].reshape(-1, 3), axis=0)) > 2


def test_a_caption_writes_its_lines_in_their_bands_and_borders_a_handoff():
    from bicpo_wbc.sim.render import BORDER, HANDOFF_COLOR, Caption, caption_font, caption_frame

    picture = np.full((360, 480, 3), 90, dtype=np.uint8)
    font = caption_font()

    def frame(header, footer, handoff=False):
        caption = Caption(header, footer, handoff)
        return np.asarray(caption_frame(picture, caption, header_lines=2, footer_lines=3, font=font)).astype(int)

    base = frame(("BICPO-VLA", '"lift the red block"'), ("t = 1.00 s", "handoff 1"))
    top = int(np.flatnonzero((base == 90).all(axis=(1, 2)))[0])  # the picture's first row
    assert base.shape[1] == 480 and base.shape[0] > 360
    assert (base[top : top + 360] == 90).all()
    other = frame(("BICPO-VLA", '"lift the blue block"'), ("t = 1.00 s", "handoff 1"))
    changed = np.flatnonzero((other != base).any(axis=(1, 2)))
    assert changed.size and changed.max() < top  # the instruction's text, in the header only
    later = frame(("BICPO-VLA", '"lift the red block"'), ("t = 1.05 s", "handoff 1"))
    assert np.flatnonzero((later != base).any(axis=(1, 2))).min() >= top + 360
    marked = frame(("BICPO-VLA", '"lift the red block"'), ("t = 1.00 s", "handoff 1"), handoff=True)
    ring = _ring(marked, top, 480, 360, BORDER)
    assert (ring == HANDOFF_COLOR).all() and (marked[top + BORDER : top + 360 - BORDER, BORDER:-BORDER] == 90).all()
    assert not (base == HANDOFF_COLOR).all(axis=2).any() and (marked[top + 360 :] == HANDOFF_COLOR).all(axis=2).any()


def test_ik_overrides_make_rows_and_bad_ones_stop_the_command_line(tmp_path, capsys):
    from bicpo_wbc import evaluate
    from bicpo_wbc.runtime.source import policy_ik_config
    from controllers.safety import IKConfigError

    assert evaluate._ik_overrides("seed=command,stream_acceleration=0.5") == (
        ("seed", "command"), ("stream_acceleration", 0.5))  # fmt: skip
    assert evaluate._ik_overrides("iterations=6") == (("iterations", 6),)
    assert evaluate._ik_overrides("stream_acceleration=none") == (("stream_acceleration", None),)
    method = evaluate.Method("m", tmp_path, ik=(("seed", "command"), ("stream_acceleration", 0.5)))
    config = method.ik_config("panda")
    assert (config.seed, config.stream_acceleration) == ("command", 0.5)
    assert config.position_tolerance == policy_ik_config("panda").position_tolerance  # the policy's own, overridden
    with pytest.raises(IKConfigError, match="no IKConfig field"):
        evaluate.Method("m", tmp_path, ik=(("speed", 1),)).ik_config("panda")
    with pytest.raises(evaluate.EvaluationError, match="own IK configuration"):
        evaluate.Method("e", None, kind="expert", ik=(("seed", "command"),))
    unbounded = evaluate.Method("m", tmp_path, ik=(("seed", "setpoint"), ("stream_acceleration", None)))
    assert (unbounded.ik_config("panda").seed, unbounded.ik_config("panda").stream_acceleration) == ("setpoint", None)
    with pytest.raises(SystemExit):  # the policies' stream bound needs the command seed
        evaluate.main(["--bundle", str(tmp_path), "--ik", "seed=setpoint"])
    assert "needs seed = 'command'" in capsys.readouterr().err


def test_each_robot_runs_its_own_default_number_of_episodes(monkeypatch):
    import bicpo_wbc.run as run

    seen = []
    monkeypatch.setattr(run, "_run", lambda robot, policy, delay, episodes, *rest: seen.append((robot, episodes)) or 0)
    for argv in (["--robot", "panda"], ["--robot", "aloha"], ["--robot", "aloha", "--episodes", "4"]):
        assert main(argv) == 0
    assert seen == [("panda", 30), ("aloha", 10), ("aloha", 4)]
    assert set(run.DEFAULT_EPISODES) == set(run.available_robots())
