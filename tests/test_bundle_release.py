"""Bundles as a release: the recipe and commit that made them, the preference report inside its
bundle, RTC bundles that refer to their host's weights, and a wheel holding what the main job
loads."""

import copy
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import bicpo_wbc.runtime.bundle as bundle_module
from bicpo_wbc import run
from bicpo_wbc.runtime.bundle import (
    PREFERENCE_REPORT,
    BundleError,
    load_bundle,
    save_bundle,
    save_derived,
    save_preference_report,
    save_rtc_bundle,
    source_commit,
)
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer
from policies.rtc import RTCConfig, RTCSampler

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "bicpo_wbc" / "checkpoints"
TINY = ModelSize(d_model=32, heads=2, layers=1)
RECIPE = {"pipeline": {"host_steps": 3000, "host_lr": 3e-4}, "data": "runs/panda/corrected-2", "episodes": 2625}


def _save(path: Path, kind: str, panda, *, seed: int = 0, recipe: dict | None = None) -> Path:
    torch.manual_seed(seed)
    tokenizer = suite_tokenizer("panda")
    layout = PairLayout(alignment="request")
    normalizer = Normalizer.from_json((SHIPPED / "panda" / "flow-matching" / "normalizer.json").read_text())
    policy = make_policy(kind, panda, layout, tokenizer, TINY)
    return save_bundle(path, robot="panda", kind=kind, policy=policy, tokenizer=tokenizer, normalizer=normalizer,
                       layout=layout, recipe=recipe)  # fmt: skip


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _git(folder: Path, *args: str) -> str:
    command = ["git", "-c", "user.name=test", "-c", "user.email=test@example.com", *args]
    return subprocess.run(command, cwd=folder, capture_output=True, text=True, check=True).stdout.strip()


def test_a_bundle_records_its_recipe_and_the_commit_that_wrote_it(panda, tmp_path):
    path = _save(tmp_path / "fm", "flow-matching", panda, recipe=RECIPE)
    bundle = load_bundle(path, robot="panda")
    assert bundle.recipe == RECIPE and json.loads((path / "bundle.json").read_text())["recipe"] == RECIPE
    assert bundle.commit == source_commit()
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    if head and Path(bundle_module.__file__).resolve().is_relative_to(REPO):  # run from a source checkout
        assert bundle.commit in (head, f"{head}-dirty")
    assert load_bundle(_save(tmp_path / "plain", "legato", panda), robot="panda").recipe is None


def test_a_recipe_must_be_json_ready_and_nothing_is_written_otherwise(panda, tmp_path):
    with pytest.raises(BundleError, match="recipe is not JSON-ready"):
        _save(tmp_path / "bad", "flow-matching", panda, recipe={"data": tmp_path})
    with pytest.raises(BundleError, match="recipe is not JSON-ready"):
        _save(tmp_path / "nan", "flow-matching", panda, recipe={"lr": float("nan")})
    assert not (tmp_path / "bad").exists() and not (tmp_path / "nan").exists()


def test_the_commit_is_the_checkouts_head_marked_dirty_by_tracked_changes(tmp_path):
    assert source_commit(tmp_path) is None  # not a git checkout
    _git(tmp_path, "init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    assert source_commit(tmp_path) is None  # nothing tracked yet
    _git(tmp_path, "add", "code.py")
    _git(tmp_path, "commit", "-q", "-m", "code")
    head = _git(tmp_path, "rev-parse", "HEAD")
    assert source_commit(tmp_path) == head
    (tmp_path / "notes.txt").write_text("untracked\n")
    assert source_commit(tmp_path) == head
    (tmp_path / "code.py").write_text("x = 2\n")
    assert source_commit(tmp_path) == f"{head}-dirty"


def test_a_derived_bundle_holds_its_preference_report(panda, tmp_path):
    reference = load_bundle(_save(tmp_path / "fm", "flow-matching", panda), robot="panda")
    assert reference.preference_report is None
    report = {"reference": "fm", "requests": 240, "pairs": 238, "ranking": {"dropped": {"margin_pairs": 16}}}
    path = save_derived(tmp_path / "fm-dpo", reference, reference.policy, recipe=RECIPE, report=report)
    derived = load_bundle(path, robot="panda", kind="flow-matching")
    assert derived.preference_report == report and derived.recipe == RECIPE
    assert json.loads((path / PREFERENCE_REPORT).read_text()) == report
    (path / PREFERENCE_REPORT).write_text("{not json")
    with pytest.raises(BundleError, match="preference.json: corrupt"):
        load_bundle(path, robot="panda")


def test_a_preference_stage_without_a_bundle_leaves_its_report_and_a_clear_error(tmp_path):
    file = save_preference_report(tmp_path / "bicpo", {"requests": 240, "pairs": 0})
    assert file == tmp_path / "bicpo" / PREFERENCE_REPORT
    with pytest.raises(BundleError, match=r"bundle.json: missing; the preference stage made no bundle here"):
        load_bundle(tmp_path / "bicpo", robot="aloha")


def test_a_missing_bundle_names_its_path_and_the_command_that_builds_it(tmp_path):
    with pytest.raises(BundleError) as error:
        load_bundle(tmp_path / "absent", robot="aloha")
    assert str(tmp_path / "absent" / "bundle.json") in str(error.value)
    assert "python -m bicpo_wbc.pipeline --robot aloha --out runs/aloha" in str(error.value)


def test_an_rtc_bundle_runs_its_hosts_weights_without_a_copy(panda, tmp_path):
    host = _save(tmp_path / "bundles" / "flow-matching", "flow-matching", panda)
    path = save_rtc_bundle(tmp_path / "bundles" / "rtc", host=host, rtc=RTCConfig(execution_horizon=8), recipe=RECIPE)
    assert sorted(p.name for p in path.iterdir()) == ["bundle.json"]
    assert json.loads((path / "bundle.json").read_text())["host"] == "../flow-matching"
    bundle, fm = load_bundle(path, robot="panda", kind="rtc"), load_bundle(host, robot="panda")
    assert isinstance(bundle.policy, RTCSampler) and bundle.policy.config == RTCConfig(execution_horizon=8)
    assert _same_weights(bundle.policy.host, fm.policy) and bundle.host == host
    assert bundle.layout == fm.layout and bundle.normalizer.to_json() == fm.normalizer.to_json()
    assert bundle.recipe == RECIPE
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "rtc").symlink_to(path, target_is_directory=True)  # no host beside the link
    assert _same_weights(load_bundle(tmp_path / "elsewhere" / "rtc", robot="panda").policy.host, fm.policy)
    shutil.move(tmp_path / "bundles", tmp_path / "moved")  # the reference is relative: the folder moves whole
    assert _same_weights(load_bundle(tmp_path / "moved" / "rtc", robot="panda").policy.host, fm.policy)
    shutil.rmtree(tmp_path / "moved" / "flow-matching")
    with pytest.raises(BundleError, match=r"rtc/bundle.json: its host '../flow-matching' \(.*moved/flow-matching\)"):
        load_bundle(tmp_path / "moved" / "rtc", robot="panda")


def test_an_rtc_bundle_needs_a_flow_matching_host_and_holds_no_weights(panda, tmp_path):
    legato = _save(tmp_path / "legato", "legato", panda)
    with pytest.raises(BundleError, match="an RTC host is a 'flow-matching' bundle"):
        save_rtc_bundle(tmp_path / "rtc", host=legato, rtc=RTCConfig())
    with pytest.raises(BundleError, match="bundle.json: missing"):
        save_rtc_bundle(tmp_path / "rtc", host=tmp_path / "absent", rtc=RTCConfig())
    host = _save(tmp_path / "fm", "flow-matching", panda)
    with pytest.raises(BundleError, match="does not fit the host"):
        save_rtc_bundle(tmp_path / "rtc", host=host, rtc=RTCConfig(execution_horizon=17))  # H = 16
    fm = load_bundle(host, robot="panda")
    with pytest.raises(BundleError, match="save_rtc_bundle"):
        save_bundle(tmp_path / "rtc", robot="panda", kind="rtc", policy=fm.policy, tokenizer=fm.tokenizer,
                    normalizer=fm.normalizer, layout=fm.layout)  # fmt: skip
    assert not (tmp_path / "rtc").exists()


def test_a_fine_tuned_rtc_bundle_keeps_its_changed_host_inside(panda, tmp_path):
    host = _save(tmp_path / "flow-matching", "flow-matching", panda)
    reference = load_bundle(save_rtc_bundle(tmp_path / "rtc", host=host, rtc=RTCConfig(beta=3.0)), robot="panda")
    tuned = copy.deepcopy(reference.policy)
    torch.manual_seed(1)
    tuned.host.load_state_dict({k: v + 0.01 * torch.randn_like(v) for k, v in tuned.host.state_dict().items()})
    path = save_derived(tmp_path / "rtc-dpo", reference, tuned, report={"pairs": 3})
    assert json.loads((path / "bundle.json").read_text())["host"] == "host"
    derived = load_bundle(path, robot="panda", kind="rtc")
    assert load_bundle(path / "host", robot="panda").kind == "flow-matching"
    assert _same_weights(derived.policy.host, tuned.host) and not _same_weights(derived.policy.host, reference.policy.host)
    assert derived.policy.config == RTCConfig(beta=3.0) and derived.preference_report == {"pairs": 3}
    with pytest.raises(BundleError, match="RTCSampler"):
        save_derived(tmp_path / "bad", reference, tuned.host)


def test_bundles_written_without_provenance_load_with_none(panda, tmp_path):
    path = _save(tmp_path / "old", "flow-matching", panda, recipe=RECIPE)
    meta = json.loads((path / "bundle.json").read_text())
    del meta["recipe"], meta["commit"]
    (path / "bundle.json").write_text(json.dumps({**meta, "rtc": None}))
    bundle = load_bundle(path, robot="panda")
    assert (bundle.recipe, bundle.commit, bundle.preference_report, bundle.host) == (None, None, None, None)


@pytest.mark.parametrize("folder", sorted(p.parent for p in SHIPPED.glob("*/*/bundle.json")), ids=lambda p: f"{p.parent.name}-{p.name}")
def test_every_shipped_bundle_loads(folder):
    bundle = load_bundle(folder, robot=folder.parent.name)
    if bundle.kind == "rtc":  # the host's weights by reference, none of its own
        assert bundle.host in (folder.parent / "flow-matching", folder / "host")
        assert not (folder / "policy").exists()


def test_the_shipped_preference_reports_live_in_their_bundles():
    assert list(SHIPPED.glob("*/*-dpo.json")) == []
    reports = {f"{p.parent.parent.name}/{p.parent.name}" for p in SHIPPED.glob("*/*/preference.json")}
    assert {"panda/bicpo", "panda/bicpo-sft", "aloha/bicpo", "aloha/flow-matching-dpo"} <= reports
    assert load_bundle(SHIPPED / "panda" / "bicpo", robot="panda").preference_report["reference"] == "bicpo-warmup"


def test_the_shipped_rtc_bundles_are_their_flow_matching_host():
    for robot in ("panda", "aloha"):
        rtc = load_bundle(SHIPPED / robot / "rtc", robot=robot, kind="rtc")
        fm = load_bundle(SHIPPED / robot / "flow-matching", robot=robot, kind="flow-matching")
        assert _same_weights(rtc.policy.host, fm.policy) and rtc.policy.config.execution_horizon == fm.layout.stride


def _main_job_bundles(robot: str) -> set[str]:
    """The bundle folders `bicpo_wbc.run` loads for `robot` under any --policy, and an RTC
    bundle's host."""
    folders = set()
    for rows in run._ROWS.values():
        for _, folder in [*rows, run._NAIVE]:
            if folder == "bicpo" and not (SHIPPED / robot / "bicpo" / "bundle.json").is_file():
                folder = "bicpo-warmup"  # the row run.py falls back to
            if (SHIPPED / robot / folder / "bundle.json").is_file():
                folders.add(folder)
    return folders


def test_the_wheel_holds_the_bundles_the_main_job_loads_and_no_other():
    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["bicpo_wbc"]
    files = {p for pattern in patterns for p in (REPO / "bicpo_wbc").glob(pattern) if p.is_file()}
    for robot in ("panda", "aloha"):
        packaged = {p.parent.name for p in files if p.name == "bundle.json" and p.parent.parent.name == robot}
        assert packaged == _main_job_bundles(robot)
        for folder in packaged:  # every file of each packaged bundle
            assert {p for p in (SHIPPED / robot / folder).rglob("*") if p.is_file()} <= files
    assert SHIPPED / "aloha" / "bicpo" / PREFERENCE_REPORT in files  # the main job's row points at it
