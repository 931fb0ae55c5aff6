"""The pipeline's preference stage: from one reference bundle, its recorded requests and pairs
are kept, and continuity-DPO and chosen-only SFT bundles are written from the same pairs, each
changing only the parameters DPO may change."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from recorded import moving_episode

import robots
from bicpo_wbc import pipeline
from bicpo_wbc.data import load_dataset, write_dataset
from bicpo_wbc.pipeline import ABLATIONS, PipelineConfig, preference_stage
from bicpo_wbc.runtime.bundle import (
    BundleError,
    load_bundle,
    save_bundle,
    save_derived,
    save_rtc_bundle,
)
from bicpo_wbc.runtime.features import Normalizer, PairLayout
from bicpo_wbc.sim import make_scene
from bicpo_wbc.train.candidates import CandidateConfig, PreferencePairs
from bicpo_wbc.train.dpo import dpo_parameters
from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer
from bicpo_wbc.train.requests import RequestBuffer
from controllers.task_space import task_space_chunk
from policies.bicpo_vla import BicpoVLA
from policies.rtc import RTCConfig

TINY = ModelSize(d_model=32, heads=2, layers=1)

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    scene = make_scene("panda")
    root = tmp_path_factory.mktemp("demos") / "panda"
    return write_dataset(root, [moving_episode(scene, s) for s in range(2)], robot="panda", fps=20.0)


def _reference(kind: str, path, seed: int = 0):
    """An untrained tiny bundle whose chunks stay within millimetres of the home pose (reachable)."""
    robot, tokenizer = robots.load_robot("panda"), suite_tokenizer("panda")
    torch.manual_seed(seed)
    layout = PairLayout(alignment="handoff" if kind == "bicpo" else "request")
    policy = make_policy("flow-matching" if kind == "rtc" else kind, robot, layout, tokenizer, TINY)
    n, home = robot.spec.n, task_space_chunk(robot, robot.spec.home[None])[0]
    std = np.r_[[0.005] * 3, [0.01] * 6, [0.001]]
    normalizer = Normalizer(home, std, np.zeros(2 * n), np.ones(2 * n), robot.spec.home, np.ones(n))
    if kind == "rtc":  # guidance on a host bundle beside it
        host = save_bundle(path.parent / f"{path.name}-host", robot="panda", kind="flow-matching", policy=policy,
                           tokenizer=tokenizer, normalizer=normalizer, layout=layout)  # fmt: skip
        return save_rtc_bundle(path, host=host, rtc=RTCConfig())
    return save_bundle(path, robot="panda", kind=kind, policy=policy, tokenizer=tokenizer, normalizer=normalizer,
                       layout=layout)  # fmt: skip


def _changed(reference, other) -> set[str]:
    """Names of the parameters that differ between two policies of the same architecture."""
    a, b = dict(reference.named_parameters()), dict(other.named_parameters())
    return {name for name in a if not torch.equal(a[name], b[name])}


@pytest.mark.parametrize("kind", ["bicpo", "rtc"])
def test_the_preference_stage_writes_dpo_and_sft_from_the_same_pairs(kind, demos, tmp_path):
    reference = _reference(kind, tmp_path / "reference")
    config = PipelineConfig(dpo_episodes=1, dpo_steps=3, candidates=CandidateConfig(margin=1e-6))
    work, dpo, sft = tmp_path / "work", tmp_path / "dpo", tmp_path / "sft"
    report = preference_stage("panda", reference, demos, work, dpo, sft, seed=0, config=config)

    assert report["pairs"] > 0 and report["requests"] == 50  # a failing run: 20 s of 50 ms cycles, a request every 8
    for bundle in (dpo, sft):
        stored = load_bundle(bundle, robot="panda")
        assert stored.preference_report["pairs"] == report["pairs"] and stored.recipe["reference"] == str(reference)
    assert report["lambda_plus"] == pytest.approx(np.mean(PreferencePairs.load(work / "part-0000" / "pairs").confidence)
                                                  * report["beta"] / 2)  # fmt: skip
    part = work / "part-0000"
    pairs, requests = PreferencePairs.load(part / "pairs"), RequestBuffer.load(part / "requests")
    assert len(pairs) == report["pairs"] and len(requests) == report["requests"]
    assert np.all(pairs.preferred_cost < pairs.rejected_cost)

    base, tuned, imitated = (load_bundle(p, robot="panda", kind=kind).policy for p in (reference, dpo, sft))
    allowed = {name for name, p in base.named_parameters() if any(p is q for q in dpo_parameters(base))}
    for policy in (tuned, imitated):
        changed = _changed(base, policy)
        assert changed and changed <= allowed
    assert _changed(tuned, imitated), "DPO and SFT optimize different objectives"
    if kind == "bicpo":
        assert isinstance(base, BicpoVLA) and "generator.W_g.weight" in _changed(base, tuned)


def test_the_preference_stage_sets_beta_from_its_pairs_mean_energy(demos, tmp_path, monkeypatch):
    from bicpo_wbc.train import dpo as dpo_module

    reference = _reference("bicpo", tmp_path / "reference")
    seen = []

    def capture(policy, pairs, requests, replay, config):
        seen.append(config)
        return policy

    monkeypatch.setattr(dpo_module, "train_dpo", capture)
    config = PipelineConfig(dpo_episodes=1, dpo_steps=3, candidates=CandidateConfig(margin=1e-6, energy_window=2),
                            dpo_beta_scale=2.5, dpo_trains="handoff")  # fmt: skip
    preference_stage("panda", reference, demos, tmp_path / "work", tmp_path / "dpo", None, seed=0, config=config)

    pairs = PreferencePairs.load(tmp_path / "work" / "part-0000" / "pairs")
    energy = np.mean(np.concatenate([pairs.preferred_energy, pairs.rejected_energy]))
    assert len(seen) == 1 and seen[0].beta == pytest.approx(2.5 / energy, rel=1e-9)
    # the energies beta comes from were scored where BICPO-VLA's two sampling steps read it, where DPO scores too
    assert load_bundle(reference, robot="panda").policy.config.sampling_steps == 2
    assert pairs.meta["energy_taus"] == [1.0, 0.5] and seen[0].taus is None and seen[0].lambda_plus is None
    # beta's energies and DPO's are on the same handoff window
    assert pairs.meta["energy_window"] == 2 and seen[0].handoff_window == 2
    assert seen[0].trains == "handoff"  # BICPO-VLA's scope from the config


@pytest.mark.slow
def test_preference_data_in_parts_is_the_same_in_two_processes_and_resumes(tmp_path, monkeypatch):
    reference = _reference("bicpo", tmp_path / "reference")
    candidates = CandidateConfig(margin=1e-6)
    kwargs = dict(episodes=2, seed=0, candidates=candidates, part=1)
    requests, pairs = pipeline.preference_data(reference, "panda", tmp_path / "work", **kwargs)
    assert sorted(p.name for p in (tmp_path / "work").iterdir()) == ["part-0000", "part-0001", pipeline.PROVENANCE_FILE]
    assert set(requests.episode.tolist()) == {0, 1} and len(pairs) > 0
    assert pairs.request.max() < len(requests) and (requests.episode[pairs.request] == 1).any()  # rows shifted
    # each part in its own worker process: the same requests and pairs
    parallel_requests, parallel = pipeline.preference_data(reference, "panda", tmp_path / "two", workers=2, **kwargs)
    np.testing.assert_array_equal(parallel_requests.handoff_q, requests.handoff_q)
    np.testing.assert_array_equal(parallel.preferred_seed, pairs.preferred_seed)
    np.testing.assert_array_equal(parallel.preferred, pairs.preferred)
    from bicpo_wbc.train import requests as requests_module

    monkeypatch.setattr(requests_module, "record_requests", None)  # nothing is recorded again
    again_requests, again = pipeline.preference_data(reference, "panda", tmp_path / "work", **kwargs)
    np.testing.assert_array_equal(again.request, pairs.request)
    np.testing.assert_array_equal(again_requests.handoff_q, requests.handoff_q)


def test_preference_data_resumes_only_on_parts_of_the_same_reference(tmp_path, monkeypatch):
    first = _reference("bicpo", tmp_path / "first")
    other = _reference("bicpo", tmp_path / "other", seed=1)
    assert pipeline.bundle_digest(first) == pipeline.bundle_digest(first)
    assert pipeline.bundle_digest(first) != pipeline.bundle_digest(other)
    from bicpo_wbc.train import requests as requests_module

    monkeypatch.setattr(requests_module, "record_requests", None)  # the checks come before any recording
    kwargs = dict(episodes=1, seed=0, candidates=CandidateConfig(margin=1e-6))
    work = tmp_path / "work"
    with pytest.raises(TypeError):  # the claim is written, then recording starts (and fails here)
        pipeline.preference_data(first, "panda", work, **kwargs)
    recorded = json.loads((work / pipeline.PROVENANCE_FILE).read_text())
    assert recorded["reference"] == pipeline.bundle_digest(first) and recorded["robot"] == "panda"
    with pytest.raises(pipeline.PreferenceDataError, match="another reference"):
        pipeline.preference_data(other, "panda", work, **kwargs)
    with pytest.raises(pipeline.PreferenceDataError, match="another candidates, seed"):
        pipeline.preference_data(first, "panda", work, **{**kwargs, "seed": 1, "candidates": CandidateConfig()})
    with pytest.raises(pipeline.PreferenceDataError, match="another part"):  # parts seed their noise by their first episode
        pipeline.preference_data(first, "panda", work, **kwargs, part=5)
    with pytest.raises(ValueError, match="part = 0"):
        pipeline.preference_data(first, "panda", tmp_path / "none", **kwargs, part=0)
    from bicpo_wbc.runtime import source

    unbounded = dataclasses.replace(source.policy_ik_config("panda"), seed="setpoint", stream_acceleration=None)
    monkeypatch.setattr(source, "policy_ik_config", lambda robot: unbounded)  # candidates mapped otherwise
    with pytest.raises(pipeline.PreferenceDataError, match="another ik"):
        pipeline.preference_data(first, "panda", work, **kwargs)
    unknown = tmp_path / "unknown"
    (unknown / "part-0000").mkdir(parents=True)
    with pytest.raises(pipeline.PreferenceDataError, match="unknown origin"):
        pipeline.preference_data(first, "panda", unknown, **kwargs)


def test_a_derived_bundle_keeps_everything_but_the_weights(tmp_path):
    reference = load_bundle(_reference("rtc", tmp_path / "rtc"), robot="panda", kind="rtc")
    path = save_derived(tmp_path / "copy", reference, reference.policy)
    copy = load_bundle(path, robot="panda", kind="rtc")
    assert copy.policy.config == reference.policy.config and copy.layout == reference.layout
    assert (tmp_path / "copy" / "host" / "normalizer.json").read_text() == (
        tmp_path / "rtc-host" / "normalizer.json"
    ).read_text()
    with pytest.raises(BundleError, match="RTCSampler"):
        save_derived(tmp_path / "bad", reference, reference.policy.host)


def test_every_ablation_variant_builds_a_distinct_policy():
    robot, tokenizer = robots.load_robot("panda"), suite_tokenizer("panda")
    configs = [make_policy("bicpo", robot, PairLayout(), tokenizer, TINY, variant).config for variant in ABLATIONS.values()]
    assert len({repr(c) for c in configs}) == len(ABLATIONS)
    with pytest.raises(ValueError, match="not BicpoConfig fields"):
        make_policy("bicpo", robot, PairLayout(), tokenizer, TINY, {"use_haa": False})
    with pytest.raises(ValueError, match="only BICPO-VLA"):
        make_policy("legato", robot, PairLayout(), tokenizer, TINY, {"use_haar": False})


def test_the_corrected_demonstrations_add_each_round_of_labelled_corrections_once(demos, tmp_path, monkeypatch):
    calls = []

    def fake_train(kind, robot, data, out, **kwargs):
        calls.append(("train", kind, data, kwargs["warmup_steps"], kwargs["steps"]))
        (out / "imitation").mkdir(parents=True)
        (out / "imitation" / "bundle.json").write_text("{}")

    def fake_record(bundle, count, **kwargs):
        calls.append(("record", bundle, count, kwargs["max_takeover"], kwargs["first"]))
        assert kwargs["store"].folder == bundle.parent / "correction-episodes"  # an interrupted round resumes
        return [dataclasses.replace(moving_episode(make_scene("panda"), 7 + kwargs["first"]), labelled_from=10)]

    monkeypatch.setattr(pipeline, "train", fake_train)
    monkeypatch.setattr(pipeline, "record_corrections", fake_record)
    config = PipelineConfig(corrections=5, max_takeover=(4, 9), correction_steps=11)
    corrected = pipeline.corrected_demonstrations("panda", demos, tmp_path, seed=0, config=config)
    assert corrected == tmp_path / "corrected-2"
    assert calls == [
        ("train", "bicpo", demos, 0, 11),
        ("record", tmp_path / "bicpo-round-1" / "imitation", 5, 4, 0),
        ("train", "bicpo", tmp_path / "corrected-1", 0, 11),  # round 2's policy learns from round 1
        ("record", tmp_path / "bicpo-round-2" / "imitation", 5, 9, 5),  # in scenes of its own
    ]
    assert [e.labelled_from for e in load_dataset(tmp_path / "corrected-1").episodes] == [0, 0, 10]
    episodes = load_dataset(corrected).episodes
    assert len(episodes) == 4 and [e.labelled_from for e in episodes] == [0, 0, 10, 10]
    assert pipeline.corrected_demonstrations("panda", demos, tmp_path, seed=0, config=config) == corrected
    assert len(calls) == 4  # the second call finds the datasets and builds nothing
    with pytest.raises(ValueError, match="no round"):
        pipeline.corrected_demonstrations("panda", demos, tmp_path, seed=0, config=PipelineConfig(max_takeover=()))


def test_the_pipeline_refuses_hosts_without_the_flow_matching_host(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        pipeline.main(["--robot", "panda", "--out", str(tmp_path), "--hosts", "legato", "training-rtc"])
    assert stop.value.code == 2 and "flow-matching" in capsys.readouterr().err
    assert pipeline.PipelineConfig().hosts == pipeline.HOSTS and "training-rtc" in pipeline.HOSTS
    defaults = pipeline.PipelineConfig()
    assert defaults.host_steps == defaults.bicpo.steps and defaults.host_continued == defaults.bicpo.continued
    assert defaults.bicpo.steps + sum(steps for steps, _ in defaults.bicpo.continued) == 38000


def test_the_preference_energy_window_reaches_the_candidates_and_so_dpo(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(pipeline, "build_all", lambda robot, out, *, seed, config: seen.append(config))
    pipeline.main(["--robot", "panda", "--out", str(tmp_path)])
    pipeline.main(["--robot", "panda", "--out", str(tmp_path), "--dpo-window", "2"])
    assert [c.candidates.energy_window for c in seen] == [None, 2]
    assert seen[1].candidates.candidates == PipelineConfig().candidates.candidates
    pipeline.main(["--robot", "panda", "--out", str(tmp_path), "--ranking", "bounded", "--dpo-trains", "continuation"])
    assert [c.candidates.rank_unbounded for c in seen] == [True, True, False]
    assert [c.dpo_trains for c in seen] == ["handoff", "handoff", "continuation"]


def test_each_robot_gets_its_own_default_budget_and_flags_override_it(tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(pipeline, "build_all", lambda robot, out, *, seed, config: seen.append((robot, config)))
    pipeline.main(["--robot", "panda", "--out", str(tmp_path)])
    pipeline.main(["--out", str(tmp_path), "--robot", "aloha"])
    pipeline.main(["--robot", "aloha", "--out", str(tmp_path), "--demonstrations", "12", "--corrections", "0"])
    panda, aloha, overridden = (config for _, config in seen)
    assert panda == PipelineConfig() and panda.ablations
    assert aloha == pipeline.robot_config("aloha") != panda
    assert (aloha.demonstrations, aloha.corrections, aloha.ablations) == (480, 240, False)
    assert aloha.bicpo == panda.bicpo and aloha.host_continued == panda.host_continued
    assert (overridden.demonstrations, overridden.corrections, overridden.ablations) == (12, 0, False)
    assert aloha.preference_stages == ("bicpo-warmup", "flow-matching") and aloha.dpo_episodes < panda.dpo_episodes
    assert aloha.preference_part < panda.preference_part == 20 and aloha.compiled and not panda.compiled
    # a takeover reaches as far into a task in seconds on either robot: requests of 8 cycles each
    periods = {name: 8 * robots.robot_spec(name).control_period for name in ("panda", "aloha")}
    reach = {name: np.array(c.max_takeover) * periods[name] for name, c in (("panda", panda), ("aloha", aloha))}
    np.testing.assert_allclose(reach["aloha"], reach["panda"], rtol=0.02)
    assert panda.preference_stages == tuple(reference for reference, _, _ in pipeline.PREFERENCE_STAGES)
    pipeline.main(["--robot", "aloha", "--out", str(tmp_path), "--preference-stages", "rtc", "--dpo-episodes", "3"])
    assert (seen[-1][1].preference_stages, seen[-1][1].dpo_episodes) == (("rtc",), 3)
    assert [robot for robot, _ in seen] == ["panda", "aloha", "aloha", "aloha"]


def test_only_the_configured_preference_stages_run_and_finished_ones_are_skipped(tmp_path, monkeypatch):
    ran = []
    monkeypatch.setattr(pipeline, "preference_stage", lambda robot, reference, data, work, dpo, sft, **kw:
                        ran.append((reference.name, work.name, dpo.name, sft.name)))  # fmt: skip
    bundles = tmp_path / "bundles"
    for name in ("bicpo-warmup", "flow-matching", "rtc", "legato", "flow-matching-dpo", "flow-matching-sft"):
        (bundles / name).mkdir(parents=True)
        (bundles / name / "bundle.json").write_text("{}")
    config = dataclasses.replace(PipelineConfig(), preference_stages=("bicpo-warmup", "flow-matching", "rtc",
                                                                       "training-rtc"))  # fmt: skip
    pipeline.preference_stages("panda", bundles, tmp_path / "demos", tmp_path, seed=0, config=config)
    # flow matching's stage is done, Legato's not configured, training-time RTC's reference not built
    assert ran == [("bicpo-warmup", "bicpo-warmup", "bicpo", "bicpo-sft"), ("rtc", "rtc", "rtc-dpo", "rtc-sft")]
    with pytest.raises(ValueError, match=r"\['bicpo'\]"):  # a DPO bundle's name, not a reference's
        pipeline.preference_stages("panda", bundles, tmp_path / "demos", tmp_path, seed=0,
                                   config=dataclasses.replace(config, preference_stages=("bicpo",)))  # fmt: skip


def test_continued_segments_train_imitation_further_before_the_warmup(demos, tmp_path, monkeypatch):
    """With continued segments, BICPO-VLA's imitation is trained on segment by segment, each in
    its own folder, and the warm-up (of the budget's scope) starts from the last; a host gets
    its segments the same way; finished parts are not trained again. `compiled` reaches every
    BICPO-VLA training and no host's."""
    calls, compiled = [], []

    def fake_train(kind, robot, data, out, **kwargs):
        calls.append(("train", kind, out.relative_to(tmp_path).as_posix(), kwargs["steps"], kwargs.get("warmup_steps"),
                      kwargs["lr"]))  # fmt: skip
        compiled.append(kwargs.get("compiled", False))
        folder = out / ("imitation" if kind == "bicpo" else "final")
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "bundle.json").write_text("{}")
        return {"imitation": folder}

    def fake_continue(source, robot, data, out, *, stage, steps, lr, trains="all", **kwargs):
        calls.append(("continue", source.relative_to(tmp_path).as_posix(), out.relative_to(tmp_path).as_posix(),
                      stage, steps, lr, trains))  # fmt: skip
        compiled.append(kwargs.get("compiled", False))
        bicpo_imitation = stage == "imitation" and out.name.startswith("bicpo-")
        folder = out / ("imitation" if bicpo_imitation else "final")
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "bundle.json").write_text("{}")
        return folder

    monkeypatch.setattr(pipeline, "train", fake_train)
    monkeypatch.setattr(pipeline, "continue_training", fake_continue)
    budget = dataclasses.replace(PipelineConfig().bicpo, steps=10, warmup_steps=4, lr=1e-3, warmup_lr=1e-4,
                                 continued=((6, 3e-4), (5, 2e-4)), warmup_trains="handoff")  # fmt: skip
    config = PipelineConfig(bicpo=budget, host_steps=10, host_continued=((6, 2e-4),), compiled=True)
    written = pipeline.bicpo_bundles("panda", demos, tmp_path, seed=0, config=config)
    assert written == {"imitation": tmp_path / "bicpo-continued-2" / "imitation",
                       "warmup": tmp_path / "bicpo-warmup" / "final"}  # fmt: skip
    host = pipeline.host_bundle("legato", "panda", demos, tmp_path, seed=0, config=config)
    assert host == tmp_path / "legato-continued-1" / "final"
    assert calls == [
        ("train", "bicpo", "bicpo", 10, 0, 1e-3),  # imitation alone
        ("continue", "bicpo/imitation", "bicpo-continued-1", "imitation", 6, 3e-4, "all"),
        ("continue", "bicpo-continued-1/imitation", "bicpo-continued-2", "imitation", 5, 2e-4, "all"),
        ("continue", "bicpo-continued-2/imitation", "bicpo-warmup", "warmup", 4, 1e-4, "handoff"),
        ("train", "legato", "legato", 10, None, config.host_lr),
        ("continue", "legato/final", "legato-continued-1", "imitation", 6, 2e-4, "all"),
    ]
    assert compiled == [True, True, True, True, False, False]
    assert pipeline.bicpo_bundles("panda", demos, tmp_path, seed=0, config=config) == written
    assert pipeline.host_bundle("legato", "panda", demos, tmp_path, seed=0, config=config) == host
    assert len(calls) == 6  # nothing trained again
    plain = pipeline.host_bundle("flow-matching", "panda", demos, tmp_path, seed=0,
                                 config=dataclasses.replace(config, host_continued=()))  # fmt: skip
    assert plain == tmp_path / "flow-matching" / "final" and calls[-1][:2] == ("train", "flow-matching")


def test_each_ablation_is_trained_as_bicpo_vla_is_and_optimized_from_its_warmup(tmp_path, monkeypatch):
    """Every ABLATIONS variant gets BICPO-VLA's stages (imitation of its architecture, the
    ablation budget's continued segment, the warm-up) on the training data, then its own
    preference stage from that warm-up with the replay data; the full model's warm-up is also
    "without BICPO"; a second call builds nothing."""
    calls = []

    def fake_train(kind, robot, data, out, *, steps, variant=None, **kwargs):
        calls.append(("train", out.relative_to(tmp_path).as_posix(), data.name, steps, variant))
        (out / "imitation").mkdir(parents=True, exist_ok=True)
        (out / "imitation" / "bundle.json").write_text(json.dumps({"variant": variant}))

    def fake_continue(source, robot, data, out, *, stage, steps, lr, **kwargs):
        calls.append((stage, out.relative_to(tmp_path).as_posix(), data.name, steps))
        folder = out / ("imitation" if stage == "imitation" else "final")
        shutil.copytree(source, folder)
        return folder

    def fake_stage(robot, reference, replay, work, dpo_out, sft_out, *, seed, config):
        calls.append(("preference", reference.relative_to(tmp_path).as_posix(), replay.name, dpo_out.name, sft_out))
        shutil.copytree(reference, dpo_out)

    monkeypatch.setattr(pipeline, "train", fake_train)
    monkeypatch.setattr(pipeline, "continue_training", fake_continue)
    monkeypatch.setattr(pipeline, "preference_stage", fake_stage)
    budget = dataclasses.replace(PipelineConfig().ablation, steps=10, warmup_steps=4, continued=((6, 3e-4),))
    config = PipelineConfig(ablation=budget)
    data, replay, bundles = tmp_path / "corrected-3", tmp_path / "demos", tmp_path / "bundles"
    pipeline.ablations("panda", data, replay, tmp_path, bundles, seed=0, config=config)
    for name, variant in ABLATIONS.items():
        run = f"ablations/{name}"
        assert calls[:4] == [
            ("train", f"{run}/bicpo", "corrected-3", 10, variant),
            ("imitation", f"{run}/bicpo-continued-1", "corrected-3", 6),
            ("warmup", f"{run}/bicpo-warmup", "corrected-3", 4),
            ("preference", f"{run}/bicpo-warmup/final", "demos", f"ablation-{name}", None),
        ]
        assert json.loads((bundles / f"ablation-{name}" / "bundle.json").read_text()) == {"variant": variant}
        del calls[:4]
    assert calls == [] and json.loads((bundles / "ablation-no-bicpo" / "bundle.json").read_text()) == {"variant": {}}
    pipeline.ablations("panda", data, replay, tmp_path, bundles, seed=0, config=config)
    assert calls == []
    assert PipelineConfig().ablation.steps + sum(s for s, _ in PipelineConfig().ablation.continued) == 22000


def test_the_segments_flag_parses_steps_at_learning_rates(tmp_path, monkeypatch, capsys):
    seen = []
    monkeypatch.setattr(pipeline, "build_all", lambda robot, out, *, seed, config: seen.append(config))
    pipeline.main(["--robot", "panda", "--out", str(tmp_path), "--continued", "8000@3e-4,16000@3e-4",
                   "--host-continued", "none", "--warmup-trains", "handoff"])  # fmt: skip
    assert seen[0].bicpo.continued == ((8000, 3e-4), (16000, 3e-4)) and seen[0].host_continued == ()
    assert seen[0].bicpo.warmup_trains == "handoff"
    for bad in ("8000", "8000@0", "0@3e-4", "8000@x"):
        with pytest.raises(SystemExit) as stop:
            pipeline.main(["--robot", "panda", "--out", str(tmp_path), "--continued", bad])
        assert stop.value.code == 2 and "--continued" in capsys.readouterr().err

@pytest.mark.slow
def test_an_interrupted_recording_of_demonstrations_resumes_from_its_store(tmp_path, monkeypatch):
    written = pipeline.demonstrations("panda", tmp_path / "demos", 2, seed=0, workers=1, instructions_per_scene=2)
    assert len(list((tmp_path / "demos-episodes").glob("*.pkl"))) == 2
    first = load_dataset(written).episodes
    shutil.rmtree(written)  # stopped before the dataset was written

    def refuse(job):
        raise AssertionError(f"demonstration {job} recorded again")

    monkeypatch.setattr(pipeline, "record_demonstration", refuse)
    again = load_dataset(pipeline.demonstrations("panda", tmp_path / "demos", 2, seed=0, workers=1,
                                                 instructions_per_scene=2)).episodes  # fmt: skip
    assert [e.instruction for e in again] == [e.instruction for e in first]
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.action, b.action)
    with pytest.raises(AssertionError, match="recorded again"):  # another folder keeps its own store
        pipeline.demonstrations("panda", tmp_path / "other", 2, seed=0, workers=1, instructions_per_scene=2)
