"""Training pairs, bundles and the policy chunk source: one boundary, consistent both ways."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from bicpo_wbc.data import load_dataset, write_dataset
from bicpo_wbc.runtime.bundle import BundleError, load_bundle, save_bundle, save_rtc_bundle
from bicpo_wbc.runtime.features import (
    ROTATION_STD_FLOOR,
    STD_FLOOR,
    Normalizer,
    PairError,
    PairLayout,
)
from bicpo_wbc.runtime.rollout import HandoffRollout
from bicpo_wbc.sim import make_scene, scene_observer
from bicpo_wbc.sim.observations import MAX_OBJECTS, TOKEN_DIM
from bicpo_wbc.train.batches import build_pairs, dataset_normalizer, history_steps, with_handoff_normalized
from bicpo_wbc.train.imitation import ModelSize, make_policy, suite_tokenizer
from bicpo_wbc.train.referents import named_objects
from controllers.task_space import task_space_chunk
from controllers.timing import ServoState
from policies.base import PolicyBatch
from policies.rtc import RTCConfig
from recorded import moving_episode


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    scene = make_scene("panda")
    root = tmp_path_factory.mktemp("demos") / "panda"
    return load_dataset(write_dataset(root, [moving_episode(scene, s) for s in range(2)], robot="panda", fps=20.0))


def test_pairs_hold_the_rolled_handoff_and_the_aligned_targets(dataset, panda):
    tokenizer = suite_tokenizer("panda")
    normalizer = Normalizer.from_stats(dataset.stats, "task")
    layout = PairLayout(history=3, stride=4, delays=(3,))
    pairs = build_pairs(dataset, panda, tokenizer, normalizer, layout, request_stride=1, n_objects=MAX_OBJECTS)
    episode = dataset.episodes[0]
    assert len(pairs) == 2 * (episode.length - 3)
    arrays = pairs.arrays(np.arange(len(pairs)))
    r, k = 10, 3
    p = r  # episode 0, delay 3, request_stride 1: pair index = r
    state = ServoState(q=episode.servo_q[r], v=episode.servo_v[r], a=episode.servo_a[r], command=episode.servo_command[r])
    handoff = HandoffRollout(panda).roll(state, episode.action[r : r + k])
    np.testing.assert_allclose(pairs.handoff[p], handoff.features.astype(np.float32))
    np.testing.assert_allclose(arrays["target"][p], normalizer.actions(episode.task_action[r + k : r + k + 16]), rtol=1e-5, atol=1e-5)
    steps, valid = history_steps(r, layout)
    assert steps.tolist() == [2, 6, 10] and valid.all()
    np.testing.assert_allclose(arrays["executed"][p], normalizer.commands(episode.servo_command[[2, 6, 10]]), atol=1e-5)
    steps, valid = history_steps(1, layout)
    assert steps.tolist() == [0, 0, 1] and valid.tolist() == [False, False, True]
    assert not arrays["history_mask"][1][:2].any() and not arrays["visual_mask"][1][:2].any()
    red_block = make_scene("panda").object_names.index("red_block")  # "pick up the red block"
    assert pairs.referents.shape == (len(pairs), 2)
    assert (pairs.referents[:, 0] == red_block).all() and (pairs.referents[:, 1] == -1).all()
    with pytest.raises(PairError):
        PairLayout(horizon=15)
    with pytest.raises(PairError, match="proprio"):
        PairLayout(proprio="velocity")
    with pytest.raises(PairError, match="action_space 'task'"):
        PairLayout(proprio="position_pose", action_space="joint")


def eager_pairs(dataset, robot, tokenizer, normalizer, layout, request_stride, n_objects):
    """Every pair's PolicyBatch fields stacked (P, ...), built pair by pair from the module
    docstring's definitions: the reference the batches gathered from frames must equal."""
    rollout, H, rows = HandoffRollout(robot), layout.horizon, {f.name: [] for f in dataclasses.fields(PolicyBatch)}
    for episode in dataset.episodes:
        actions = episode.task_action if layout.action_space == "task" else episode.action
        ids, mask = tokenizer.encode([episode.instruction], length=layout.max_instruction)
        objects = episode.objects.reshape(episode.length, n_objects, -1)
        present = np.any(objects != 0, axis=-1)
        proprio = layout.proprio_features(episode.state, normalizer, robot)
        for k in layout.delays:
            for r in range(0, episode.length - k, request_stride):
                start = r + k if layout.alignment == "handoff" else r
                if start < episode.labelled_from:
                    continue
                steps = r - layout.stride * np.arange(layout.history - 1, -1, -1)
                valid, steps = steps >= 0, np.maximum(steps, 0)
                state = ServoState(episode.servo_q[r], episode.servo_v[r], episode.servo_a[r], episode.servo_command[r])
                held = lambda first: np.minimum(np.arange(first, first + H), episode.length - 1)  # noqa: E731
                rows["instruction"].append(ids[0].numpy())
                rows["instruction_mask"].append(mask[0].numpy())
                rows["visual"].append(normalizer.objects(objects[steps], present[steps]))
                rows["visual_mask"].append(present[steps] & valid[:, None])
                rows["proprio"].append(proprio[steps])
                rows["executed"].append(normalizer.commands(episode.servo_command[steps]))
                rows["history_mask"].append(valid)
                rows["handoff"].append(normalizer.handoff(rollout.roll(state, episode.action[r : r + k]).features))
                rows["prefix"].append(normalizer.actions(actions[held(r)]))
                rows["delay"].append(k)
                rows["target"].append(normalizer.actions(actions[held(start)]))
                rows["referents"].append(named_objects(episode.instruction, objects[r], present[r]))
    kinds = {"instruction": np.int64, "instruction_mask": bool, "visual_mask": bool, "history_mask": bool,
             "delay": np.int64, "referents": np.int64}  # fmt: skip
    return {name: np.stack(values).astype(kinds.get(name, np.float32)) for name, values in rows.items()}


@pytest.mark.parametrize(
    "alignment, proprio, request_stride, labelled_from",
    [("handoff", "position_pose", 2, 0), ("request", "position_velocity", 1, 0), ("handoff", "position", 1, 9)],
)
def test_batches_gathered_from_frames_equal_the_pairs_built_one_by_one(
    dataset, panda, alignment, proprio, request_stride, labelled_from
):
    tokenizer, normalizer = suite_tokenizer("panda"), dataset_normalizer(dataset, "task", MAX_OBJECTS)
    normalizer = dataclasses.replace(normalizer, handoff_mean=np.full(48, 0.1), handoff_std=np.full(48, 2.0))
    episodes = (dataset.episodes[0], dataclasses.replace(dataset.episodes[1], labelled_from=labelled_from))
    data = dataclasses.replace(dataset, episodes=episodes)
    layout = PairLayout(history=4, stride=5, delays=(3, 5), alignment=alignment, proprio=proprio)
    pairs = build_pairs(data, panda, tokenizer, normalizer, layout, request_stride=request_stride,
                        n_objects=MAX_OBJECTS)  # fmt: skip
    eager = eager_pairs(data, panda, tokenizer, normalizer, layout, request_stride, MAX_OBJECTS)
    assert len(pairs) == len(eager["target"]) > 40
    index = np.random.default_rng(0).integers(0, len(pairs), 64)
    for chosen in (np.arange(len(pairs)), index):
        arrays, batch = pairs.arrays(chosen), pairs.batch(chosen)
        assert list(arrays) == [f.name for f in dataclasses.fields(PolicyBatch)]
        for name, value in eager.items():
            assert arrays[name].dtype == value.dtype and np.array_equal(arrays[name], value[chosen]), name
            assert torch.equal(getattr(batch, name), torch.from_numpy(value[chosen])), name
    train, val = pairs.split(0.25, seed=3)
    order = np.random.default_rng(3).permutation(len(pairs))
    cut = int(round(0.25 * len(pairs)))
    for part, rows in ((train, order[cut:]), (val, order[:cut])):
        np.testing.assert_array_equal(part.arrays(np.arange(len(part)))["target"], eager["target"][rows])
    assert [len(b.target) for b in val.batches(8)] == [8] * (len(val) // 8) + ([len(val) % 8] if len(val) % 8 else [])
    assert torch.equal(torch.cat([b.target for b in val.batches(8)]), torch.from_numpy(eager["target"][order[:cut]]))


def test_pose_proprio_is_the_position_and_its_normalized_forward_kinematics(dataset, panda):
    normalizer = Normalizer.from_stats(dataset.stats, "task")
    state = dataset.episodes[0].state[[0, 30]].astype(np.float64)
    n = panda.spec.n
    features = PairLayout(proprio="position_pose").proprio_features(state, normalizer, panda)
    assert features.shape == (2, PairLayout(proprio="position_pose").proprio_dim(panda.spec)) == (2, n + 10)
    np.testing.assert_allclose(features[:, :n], normalizer.proprio(state)[:, :n])
    pose = features[:, n:] * normalizer.action_std + normalizer.action_mean
    hand = panda.fk(state[1, :n])[0]
    np.testing.assert_allclose(pose[1, :3], hand[:3, 3], atol=1e-9)
    assert np.linalg.norm(pose[1, :3] - pose[0, :3]) > 0.01  # the episode moves the hand
    assert np.allclose(PairLayout(proprio="position").proprio_features(state, normalizer, panda), features[:, :n])
    past = state.copy()
    past[:, n - 1] = panda.spec.position_max[n - 1] + 1e-6  # a measured gripper a hair past its limit
    at_limit = PairLayout(proprio="position_pose").proprio_features(past, normalizer, panda)
    assert np.isfinite(at_limit).all() and np.allclose(at_limit[:, n : n + 9], features[:, n : n + 9])


def test_object_tokens_normalize_over_the_real_rows_and_padding_stays_zero(dataset, panda):
    normalizer = dataset_normalizer(dataset, "task", MAX_OBJECTS)
    tokens = np.concatenate([e.objects.reshape(-1, TOKEN_DIM) for e in dataset.episodes]).astype(np.float64)
    real = tokens[np.any(tokens != 0, axis=1)]
    assert len(real) < len(tokens)  # the suite pads its scenes' objects to MAX_OBJECTS rows
    np.testing.assert_allclose(normalizer.object_mean, real.mean(0))
    np.testing.assert_allclose(normalizer.object_std, np.maximum(real.std(0), STD_FLOOR))
    episode = dataset.episodes[0]
    objects = episode.objects.reshape(episode.length, MAX_OBJECTS, TOKEN_DIM).astype(np.float64)
    present = np.any(objects != 0, axis=-1)
    normalized = normalizer.objects(objects, present)
    assert np.all(normalized[~present] == 0)
    np.testing.assert_allclose(normalized[present], (objects[present] - real.mean(0)) / normalizer.object_std)
    pairs = build_pairs(dataset, panda, suite_tokenizer("panda"), normalizer, PairLayout(history=1, delays=(3,)),
                        request_stride=1, n_objects=MAX_OBJECTS)  # fmt: skip
    np.testing.assert_allclose(pairs.arrays(np.array([5]))["visual"][0, 0], normalized[5], atol=1e-5)
    red_block = make_scene("panda").object_names.index("red_block")  # referents read the raw tokens
    assert (pairs.referents[:, 0] == red_block).all()
    with pytest.raises(PairError, match="no object rows"):
        dataset_normalizer(dataclasses.replace(dataset, episodes=()), "task", MAX_OBJECTS)


def test_normalizer_json_round_trip_and_older_bundles_keep_raw_object_tokens(dataset):
    normalizer = dataset_normalizer(dataset, "task", MAX_OBJECTS)
    again = Normalizer.from_json(normalizer.to_json())
    for field in dataclasses.fields(Normalizer):
        np.testing.assert_array_equal(getattr(again, field.name), getattr(normalizer, field.name))
    older = json.loads(normalizer.to_json())
    del older["object_mean"], older["object_std"]
    raw = Normalizer.from_json(json.dumps(older))
    tokens = np.arange(2 * TOKEN_DIM, dtype=float).reshape(2, TOKEN_DIM)
    assert raw.object_mean is None and raw.objects(tokens, np.array([True, False])) is tokens
    assert Normalizer.from_json(Normalizer.from_stats(dataset.stats, "task").to_json()).object_std is None


def test_handoff_features_are_normalized_by_the_pairs_own_statistics(dataset, panda):
    raw_normalizer = Normalizer.from_stats(dataset.stats, "task")
    layout = PairLayout(delays=(3, 5))
    raw = build_pairs(dataset, panda, suite_tokenizer("panda"), raw_normalizer, layout, n_objects=MAX_OBJECTS)
    pairs, normalizer = with_handoff_normalized(raw, raw_normalizer)
    std = np.maximum(raw.handoff.astype(np.float64).std(0), STD_FLOOR)
    np.testing.assert_allclose(normalizer.handoff_std, std)
    np.testing.assert_allclose(pairs.handoff, (raw.handoff - normalizer.handoff_mean) / std, atol=1e-4)
    moving = raw.handoff.std(0) > STD_FLOOR
    np.testing.assert_allclose(pairs.handoff.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(pairs.handoff.std(0)[moving], 1.0, atol=1e-3)
    every = np.arange(len(raw))
    np.testing.assert_array_equal(pairs.arrays(every)["target"], raw.arrays(every)["target"])
    assert pairs.frames is raw.frames  # nothing else changes
    again = build_pairs(dataset, panda, suite_tokenizer("panda"), normalizer, layout, n_objects=MAX_OBJECTS)
    np.testing.assert_allclose(again.handoff, pairs.handoff, atol=1e-5)  # what a bundle's replay builds
    with pytest.raises(PairError, match="normalized already"):
        with_handoff_normalized(pairs, normalizer)
    loaded = Normalizer.from_json(normalizer.to_json())
    np.testing.assert_array_equal(loaded.handoff_std, normalizer.handoff_std)


def test_task_space_rotation_entries_have_their_own_std_floor(dataset):
    stats = json.loads(json.dumps(dataset.stats))
    stats["action.task"]["std"] = [0.0] * 10
    stats["action"]["std"] = [0.0] * 8
    task = Normalizer.from_stats(stats, "task")
    assert task.action_std.tolist() == [STD_FLOOR] * 3 + [ROTATION_STD_FLOOR] * 6 + [STD_FLOOR]
    assert Normalizer.from_stats(stats, "joint").action_std.tolist() == [STD_FLOOR] * 8
    assert task.command_std.tolist() == [STD_FLOOR] * 8


def test_bundles_round_trip_and_reject_what_they_are_not(dataset, panda, tmp_path):
    tokenizer = suite_tokenizer("panda")
    normalizer = Normalizer.from_stats(dataset.stats, "task")
    layout = PairLayout()
    policy = make_policy("bicpo", panda, layout, tokenizer, ModelSize(d_model=32, heads=2, layers=1))
    path = save_bundle(tmp_path / "b", robot="panda", kind="bicpo", policy=policy, tokenizer=tokenizer,
                       normalizer=normalizer, layout=layout, handoff_active=False)
    bundle = load_bundle(path, robot="panda")
    assert bundle.kind == "bicpo" and bundle.layout == layout and not bundle.handoff_active
    for a, b in zip(policy.state_dict().values(), bundle.policy.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(BundleError, match="built for robot 'panda', not 'aloha'"):
        load_bundle(path, robot="aloha")
    with pytest.raises(BundleError, match="holds a 'bicpo' policy, not 'legato'"):
        load_bundle(path, robot="panda", kind="legato")
    (path / "policy" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(BundleError, match="model.safetensors"):
        load_bundle(path, robot="panda")
    (path / "bundle.json").write_text("{not json")
    with pytest.raises(BundleError, match="bundle.json: corrupt"):
        load_bundle(path, robot="panda")
    with pytest.raises(BundleError, match="missing"):
        load_bundle(tmp_path / "absent", robot="panda")


@pytest.mark.parametrize("kind", ["flow-matching", "legato"])
def test_host_bundles_round_trip(dataset, panda, tmp_path, kind):
    """Legato's config nests the host's FlowMatchingConfig: the checkpoint rebuilds both."""
    tokenizer = suite_tokenizer("panda")
    layout = PairLayout(alignment="request")
    policy = make_policy(kind, panda, layout, tokenizer, ModelSize(d_model=32, heads=2, layers=1))
    path = save_bundle(tmp_path / kind, robot="panda", kind=kind, policy=policy, tokenizer=tokenizer,
                       normalizer=Normalizer.from_stats(dataset.stats, "task"), layout=layout)  # fmt: skip
    loaded = load_bundle(path, robot="panda", kind=kind).policy
    assert loaded.config == policy.config
    for a, b in zip(policy.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("proprio", ["position_velocity", "position", "position_pose"])
def test_the_policy_source_builds_what_the_training_pairs_hold(panda, tmp_path, proprio):
    """A policy run in the executor, recorded as a demonstration: the batch the source built at
    each request equals the training pair of that request cycle (history, masks, handoff)."""
    from bicpo_wbc.episodes import run_episode
    from bicpo_wbc.runtime.bundle import Bundle
    from bicpo_wbc.runtime.executor import FixedDelay
    from bicpo_wbc.runtime.source import bundle_source, policy_ik_config
    from bicpo_wbc.sim import sample_task
    from bicpo_wbc.train.requests import RecordingSource
    from controllers.ik import ChunkIK

    scene, tokenizer = make_scene("panda"), suite_tokenizer("panda")
    layout = PairLayout(delays=(4,), proprio=proprio)
    n, home = panda.spec.n, task_space_chunk(panda, panda.spec.home[None])[0]
    std = np.r_[[0.005] * 3, [0.01] * 6, [0.001]]
    normalizer = Normalizer(home, std, np.full(2 * n, 0.1), np.full(2 * n, 0.5), panda.spec.home, np.full(n, 0.3),
                            object_mean=np.full(TOKEN_DIM, 0.2), object_std=np.full(TOKEN_DIM, 0.05),
                            handoff_mean=np.full(6 * n, 0.1), handoff_std=np.full(6 * n, 2.0))  # fmt: skip
    torch.manual_seed(0)
    bundle = Bundle("panda", "bicpo", make_policy("bicpo", panda, layout, tokenizer, ModelSize(32, 2, 1)), tokenizer,
                    normalizer, layout, handoff_active=True)  # fmt: skip
    rng = np.random.default_rng(3)
    scene.reset(rng)
    task = sample_task(scene, rng)
    sources, requests_seen = [], []

    class Remembering(RecordingSource):
        def __call__(self, request):
            requests_seen.append(request)
            return super().__call__(request)

    def factory(scene, task, rng):
        observe = scene_observer(scene)
        sources.append(bundle_source(bundle, observe, scene.robot, task.instruction, source_class=Remembering))
        return sources[-1]

    mapper = ChunkIK(panda, policy_ik_config("panda")).mapper("task", accept_infeasible=True)
    result = run_episode(scene, task, factory, mapper, FixedDelay(4), layout.stride, 2.0, rng, record=True)
    dataset = load_dataset(write_dataset(tmp_path / "panda", list(result.episodes), robot="panda", fps=20.0))
    pairs = build_pairs(dataset, panda, tokenizer, normalizer, layout, request_stride=1, n_objects=MAX_OBJECTS)
    requests = sources[0].buffer()
    arrays = pairs.arrays(np.arange(len(pairs)))
    assert len(requests) >= 4 and requests.proprio.shape[-1] == layout.proprio_dim(panda.spec)
    for j, cycle in enumerate(requests.cycle):
        for name in ("visual", "visual_mask", "proprio", "executed", "history_mask", "instruction"):
            # the dataset stores measured states in float32: their forward kinematics (the
            # "position_pose" features, over a 5 mm std) differ from the run's by ~1e-5
            atol = 1e-4 if name == "proprio" else 1e-5
            np.testing.assert_allclose(getattr(requests, name)[j], arrays[name][cycle], atol=atol, err_msg=name)
        np.testing.assert_allclose(requests.handoff[j], pairs.handoff[cycle], atol=1e-5)
    silent = bundle_source(
        dataclasses.replace(bundle, handoff_active=False), scene_observer(scene), scene.robot, task.instruction
    )
    assert not np.allclose(normalizer.handoff(np.zeros(6 * n)), 0.0)  # zero features do not normalize to zero
    assert requests_seen and not silent.batch(requests_seen[-1]).handoff.any()  # trained without them: zeros


def test_pairs_target_only_the_expert_labelled_cycles(dataset, panda):
    tokenizer = suite_tokenizer("panda")
    normalizer = Normalizer.from_stats(dataset.stats, "task")
    episode = dataset.episodes[0]
    corrected = dataclasses.replace(dataset, episodes=(dataclasses.replace(episode, labelled_from=20),))
    for alignment, first in (("handoff", 20 - 3), ("request", 20)):
        layout = PairLayout(history=3, stride=4, delays=(3,), alignment=alignment)
        pairs = build_pairs(corrected, panda, tokenizer, normalizer, layout, request_stride=1, n_objects=MAX_OBJECTS)
        assert len(pairs) == episode.length - 3 - first  # requests r = first .. length - 4
        start = first + 3 if alignment == "handoff" else first
        target = pairs.arrays(np.array([0]))["target"][0]
        np.testing.assert_allclose(target, normalizer.actions(episode.task_action[start : start + 16]),
                                   rtol=1e-5, atol=1e-5)  # fmt: skip


def test_history_dropout_cuts_the_history_to_the_request_step(dataset, panda):
    layout = PairLayout(history=3, stride=4, delays=(3,))
    normalizer = Normalizer.from_stats(dataset.stats, "task")
    pairs = build_pairs(dataset, panda, suite_tokenizer("panda"), normalizer, layout, n_objects=MAX_OBJECTS)
    full = pairs.sampler()(torch.Generator().manual_seed(0), 64)
    cut = pairs.sampler(history_dropout=1.0)(torch.Generator().manual_seed(0), 64)
    half = pairs.sampler(history_dropout=0.5)(torch.Generator().manual_seed(0), 64)
    assert full.history_mask[:, :-1].any() and torch.equal(cut.history_mask[:, -1], full.history_mask[:, -1])
    assert not cut.history_mask[:, :-1].any() and not cut.visual_mask[:, :-1].any()
    assert torch.equal(cut.visual_mask[:, -1], full.visual_mask[:, -1]) and torch.equal(cut.target, full.target)
    dropped = ~half.history_mask[:, :-1].any(dim=1) & full.history_mask[:, :-1].any(dim=1)
    assert 10 < int(dropped.sum()) < 54  # about half of the 64
    with pytest.raises(PairError, match="history_dropout"):
        pairs.sampler(history_dropout=1.5)


def test_the_warm_up_stage_restarts_its_schedule_at_its_own_learning_rate(dataset, tmp_path):
    from bicpo_wbc.train.imitation import train

    written = train("bicpo", "panda", dataset.root, tmp_path, steps=2, warmup_steps=2, lr=1e-3, warmup_lr=2e-4,
                    batch_size=4, size=ModelSize(16, 2, 1), progress=False)  # fmt: skip
    assert set(written) == {"imitation", "warmup"}

    def peak(stage):
        lines = (tmp_path / f"trainer-{stage}" / "log.jsonl").read_text().splitlines()
        return max(json.loads(line)["lr"] for line in lines if '"lr"' in line)

    assert peak("imitation") == pytest.approx(1e-3) and peak("warmup") == pytest.approx(2e-4)


def test_continued_training_starts_from_the_bundle_and_keeps_its_normalization(dataset, tmp_path):
    from bicpo_wbc.train.imitation import continue_training, train

    size = ModelSize(16, 2, 1)
    source = train("bicpo", "panda", dataset.root, tmp_path / "source", steps=2, warmup_steps=0, lr=1e-3,
                   batch_size=4, size=size, progress=False)["imitation"]  # fmt: skip
    scene = make_scene("panda")
    other = load_dataset(write_dataset(tmp_path / "other", [moving_episode(scene, s, cycles=50) for s in (5, 6)],
                                       robot="panda", fps=20.0))  # fmt: skip
    before = load_bundle(source, robot="panda")
    fresh_stats = dataset_normalizer(other, before.layout.action_space, MAX_OBJECTS)
    assert not np.allclose(fresh_stats.action_mean, before.normalizer.action_mean)

    continued = {}
    for stage in ("imitation", "warmup"):
        path = continue_training(source, "panda", other.root, tmp_path / stage, stage=stage, steps=2, lr=1e-3,
                                 batch_size=4, progress=False)  # fmt: skip
        continued[stage] = load_bundle(path, robot="panda")
        assert path.name == ("imitation" if stage == "imitation" else "final")
        assert (path / "normalizer.json").read_text() == (source / "normalizer.json").read_text()
    assert not continued["imitation"].handoff_active and continued["warmup"].handoff_active
    # Two AdamW steps at 1e-3 move each weight by at most ~2e-3: the source's weights, trained on.
    weights = continued["imitation"].policy.state_dict()
    moved = {k: (weights[k] - w).abs().max().item() for k, w in before.policy.state_dict().items()}
    assert max(moved.values()) < 5e-3 and max(moved.values()) > 1e-4

    frozen = continue_training(source, "panda", other.root, tmp_path / "frozen", stage="warmup", steps=2, lr=1e-3,
                               batch_size=4, progress=False, trains="continuation")  # fmt: skip
    after = load_bundle(frozen, robot="panda").policy
    tuned = {id(p) for p in after.continuation_parameters()}
    changed = {n for (n, p), q in zip(after.named_parameters(), before.policy.parameters()) if not torch.equal(p, q)}
    allowed = {n for n, p in after.named_parameters() if id(p) in tuned}
    assert changed and changed <= allowed  # the semantic pathway is exactly the source's
    assert all(p.requires_grad for p in after.parameters())

    pathway = continue_training(source, "panda", other.root, tmp_path / "pathway", stage="warmup", steps=2, lr=1e-3,
                                batch_size=4, progress=False, trains="handoff")  # fmt: skip
    after = load_bundle(pathway, robot="panda").policy
    tuned = {id(p) for p in after.handoff_parameters()}
    changed = {n for (n, p), q in zip(after.named_parameters(), before.policy.parameters()) if not torch.equal(p, q)}
    assert changed and changed <= {n for n, p in after.named_parameters() if id(p) in tuned}
    assert any(n.startswith("generator.W_g") for n in changed)  # W_g starts at zero and moves first

    with pytest.raises(ValueError, match="stage 'dpo'"):
        continue_training(source, "panda", other.root, tmp_path / "x", stage="dpo", steps=1, lr=1e-3)
    with pytest.raises(ValueError, match="trains 'some'"):
        continue_training(source, "panda", other.root, tmp_path / "x", stage="warmup", steps=1, lr=1e-3, trains="some")


@pytest.mark.parametrize("kind", ["flow-matching", "legato", "training-rtc"])
def test_a_host_continues_its_one_stage_from_its_bundle(kind, dataset, tmp_path):
    from bicpo_wbc.train.imitation import continue_training, train

    size = ModelSize(16, 2, 1)
    host = train(kind, "panda", dataset.root, tmp_path / "host", steps=2, lr=1e-3, batch_size=4, size=size,
                 progress=False)["imitation"]  # fmt: skip
    before = load_bundle(host, robot="panda")
    path = continue_training(host, "panda", dataset.root, tmp_path / "more", stage="imitation", steps=2, lr=1e-3,
                             batch_size=4, progress=False)  # fmt: skip
    after = load_bundle(path, robot="panda")
    assert path == tmp_path / "more" / "final" and after.kind == kind and after.handoff_active == before.handoff_active
    assert after.layout == before.layout and (path / "normalizer.json").read_text() == (host / "normalizer.json").read_text()
    moved = [(p - q).abs().max().item() for p, q in zip(after.policy.parameters(), before.policy.parameters())]
    assert 1e-4 < max(moved) < 5e-3  # two AdamW steps on the host's own weights
    assert after.recipe["continued_from"] == str(host) and after.recipe["stages"][-1]["steps"] == 2
    with pytest.raises(ValueError, match="one stage, imitation of every parameter"):
        continue_training(host, "panda", dataset.root, tmp_path / "x", stage="warmup", steps=1, lr=1e-3)
    with pytest.raises(ValueError, match="one stage, imitation of every parameter"):
        continue_training(host, "panda", dataset.root, tmp_path / "x", stage="imitation", steps=1, lr=1e-3,
                          trains="continuation")  # fmt: skip
    if kind == "flow-matching":
        rtc = save_rtc_bundle(tmp_path / "rtc", host=host, rtc=RTCConfig())
        with pytest.raises(ValueError, match="continue its flow-matching host"):
            continue_training(rtc, "panda", dataset.root, tmp_path / "z", stage="imitation", steps=1, lr=1e-3)


def test_an_interrupted_stage_resumes_from_its_latest_checkpoint(dataset, tmp_path):
    import shutil

    from bicpo_wbc.train.imitation import latest_checkpoint, train

    size = ModelSize(16, 2, 1)
    kwargs = dict(steps=4, lr=1e-3, batch_size=4, size=size, progress=False)
    whole = train("flow-matching", "panda", dataset.root, tmp_path / "whole", **kwargs)["imitation"]
    cut = tmp_path / "cut"
    train("flow-matching", "panda", dataset.root, cut, **kwargs)
    trainer_dir = cut / "trainer-imitation"
    assert latest_checkpoint(trainer_dir).name == "step_0000004"
    shutil.rmtree(trainer_dir / "step_0000004")  # stopped after step 3: its checkpoint is the latest
    shutil.rmtree(cut / "final")
    assert latest_checkpoint(trainer_dir).name == "step_0000003"
    resumed = train("flow-matching", "panda", dataset.root, cut, **kwargs)["imitation"]
    a, b = load_bundle(whole, robot="panda").policy.state_dict(), load_bundle(resumed, robot="panda").policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert latest_checkpoint(tmp_path / "nothing") is None


def _eager_backend_compile(monkeypatch):
    """nn.Module.compile through dynamo with the eager backend: the compiled call path without
    inductor's minutes of C++ compilation, and the same arithmetic as the uncompiled modules."""
    compile_module = torch.nn.Module.compile
    monkeypatch.setattr(torch.nn.Module, "compile", lambda self, **kw: compile_module(self, backend="eager"))


def test_compiled_networks_keep_their_keys_and_their_bundles_load_into_an_uncompiled_policy(
    dataset, panda, tmp_path, monkeypatch
):
    import copy

    from bicpo_wbc.train.imitation import compile_networks
    from test_bicpo_vla import make_batch

    _eager_backend_compile(monkeypatch)
    tokenizer, layout = suite_tokenizer("panda"), PairLayout()
    policy = make_policy("bicpo", panda, layout, tokenizer, ModelSize(d_model=32, heads=2, layers=1))
    eager = copy.deepcopy(policy)
    assert compile_networks(policy)
    compiled = [policy.generator.expert, *policy.history.blocks, policy.history.visual, policy.router]
    assert all(m._compiled_call_impl is not None for m in compiled)
    assert eager.generator.expert._compiled_call_impl is None
    assert list(policy.state_dict()) == list(eager.state_dict())  # no "_orig_mod." prefixes
    batch = make_batch(policy.config, torch.Generator().manual_seed(0), batch=3, steps=layout.history, objects=4)

    def chunk(p):
        with torch.no_grad():
            return p.sample(p.condition(batch), generator=torch.Generator().manual_seed(1))

    assert torch.equal(chunk(policy), chunk(eager))
    loss = policy.loss(batch, generator=torch.Generator().manual_seed(2))
    loss.backward()
    torch.optim.SGD(policy.parameters(), lr=0.1).step()  # weights the eager copy does not have
    path = save_bundle(tmp_path / "b", robot="panda", kind="bicpo", policy=policy, tokenizer=tokenizer,
                       normalizer=Normalizer.from_stats(dataset.stats, "task"), layout=layout)  # fmt: skip
    loaded = load_bundle(path, robot="panda").policy
    assert loaded.generator.expert._compiled_call_impl is None
    assert list(loaded.state_dict()) == list(policy.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), policy.state_dict().values()))
    assert torch.equal(chunk(loaded), chunk(policy)) and not torch.equal(chunk(loaded), chunk(eager))


def test_training_compiled_learns_what_eager_training_learns(dataset, tmp_path, monkeypatch):
    """Both stages (the warm-up trains the continuation pathway alone, so the compiled modules
    see other parameters frozen) give the bundles eager training gives, with the same keys."""
    from bicpo_wbc.train.imitation import train

    kwargs = dict(steps=2, warmup_steps=2, lr=1e-3, batch_size=4, size=ModelSize(16, 2, 1), progress=False)
    eager = train("bicpo", "panda", dataset.root, tmp_path / "eager", **kwargs)
    _eager_backend_compile(monkeypatch)
    compiled = train("bicpo", "panda", dataset.root, tmp_path / "compiled", compiled=True, **kwargs)
    for stage in ("imitation", "warmup"):
        a = load_bundle(eager[stage], robot="panda").policy.state_dict()
        b = load_bundle(compiled[stage], robot="panda").policy.state_dict()
        assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_without_a_working_torch_compile_the_policy_trains_eagerly(panda, monkeypatch):
    from bicpo_wbc.train.imitation import compile_networks, main

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch, "compile", broken)
    policy = make_policy("bicpo", panda, PairLayout(), suite_tokenizer("panda"), ModelSize(16, 2, 1))
    with pytest.warns(UserWarning, match="no C\\+\\+ compiler"):
        assert not compile_networks(policy)
    assert policy.generator.expert._compiled_call_impl is None
    host = make_policy("flow-matching", panda, PairLayout(alignment="request"), suite_tokenizer("panda"),
                       ModelSize(16, 2, 1))  # fmt: skip
    with pytest.raises(ValueError, match="not a FlowMatchingPolicy"):
        compile_networks(host)
    with pytest.raises(SystemExit) as exit_info:
        main(["--robot", "panda", "--data", "d", "--policy", "legato", "--compile", "--out", "o"])
    assert exit_info.value.code == 2
