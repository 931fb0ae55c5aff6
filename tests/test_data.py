"""Dataset storage: exact round trip, LeRobot-style layout, statistics, (r, k) pairs."""

import dataclasses
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from bicpo_wbc.data import DatasetError, Episode, generate_episodes, load_dataset, request_pairs, write_dataset


def make_synthetic_episode(seed: int, n: int = 3, length: int = 12) -> Episode:
    """Module level, so worker processes can run it."""
    rng = np.random.default_rng(seed)
    action = np.cumsum(rng.normal(size=(length, n)), axis=0)
    return Episode(
        instruction=["pick up the red block", "push the blue block to the left"][seed % 2],
        state=rng.normal(size=(length, 2 * n)).astype(np.float32),
        objects=rng.normal(size=(length, 4)).astype(np.float32),
        action=action,
        task_action=rng.normal(size=(length, 5)),
        servo_q=action + 1e-3,
        servo_v=rng.normal(size=(length, n)),
        servo_a=rng.normal(size=(length, n)),
        servo_command=np.vstack([action[:1], action[:-1]]),
        success=bool(seed % 3),
        seed=seed,
    )


def test_round_trip_is_exact_and_the_layout_is_lerobots(tmp_path):
    episodes = [make_synthetic_episode(s) for s in range(4)]
    root = write_dataset(tmp_path / "ds", episodes, robot="panda", fps=20.0)
    dataset = load_dataset(root)
    assert dataset.robot == "panda"
    for original, loaded in zip(episodes, dataset.episodes):
        assert loaded.instruction == original.instruction and loaded.success == original.success
        for name, value in original.columns().items():
            np.testing.assert_array_equal(loaded.columns()[name], value)
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4 and info["total_frames"] == 48 and info["total_tasks"] == 2
    assert info["features"]["action"] == {"dtype": "float64", "shape": [3]}
    table = pq.read_table(root / "data" / "chunk-000" / "episode_000002.parquet")
    assert table.column("index").to_pylist() == list(range(24, 36))
    assert set(table.column("episode_index").to_pylist()) == {2}
    tasks = [json.loads(line) for line in (root / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert tasks[table.column("task_index")[0].as_py()]["task"] == episodes[2].instruction


def test_the_first_labelled_cycle_round_trips_and_old_records_read_as_zero(tmp_path):
    episodes = [dataclasses.replace(make_synthetic_episode(0), labelled_from=5), make_synthetic_episode(1)]
    root = write_dataset(tmp_path / "ds", episodes, robot="panda", fps=20.0)
    assert [e.labelled_from for e in load_dataset(root).episodes] == [5, 0]
    records = [json.loads(line) for line in (root / "meta" / "episodes.jsonl").read_text().splitlines()]
    for record in records:
        del record["labelled_from"]  # a dataset written before corrections existed
    (root / "meta" / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert [e.labelled_from for e in load_dataset(root).episodes] == [0, 0]
    with pytest.raises(DatasetError, match="labelled_from = 12"):
        write_dataset(tmp_path / "bad", [dataclasses.replace(episodes[1], labelled_from=12)], robot="panda", fps=20.0)


def test_statistics_are_computed_over_every_frame(tmp_path):
    episodes = [make_synthetic_episode(s) for s in range(3)]
    dataset = load_dataset(write_dataset(tmp_path / "ds", episodes, robot="panda", fps=20.0))
    actions = np.concatenate([e.action for e in episodes])
    np.testing.assert_allclose(dataset.stats["action"]["mean"], actions.mean(axis=0))
    np.testing.assert_allclose(dataset.stats["action"]["std"], actions.std(axis=0))
    np.testing.assert_allclose(dataset.stats["action"]["max"], actions.max(axis=0))


def test_request_pairs_rebuild_state_outgoing_and_target(tmp_path):
    episode = make_synthetic_episode(0)
    dataset = load_dataset(write_dataset(tmp_path / "ds", [episode], robot="panda", fps=20.0))
    pairs = list(request_pairs(dataset, horizon=4, delays=(3,), history=2))
    assert [p.request for p in pairs] == list(range(9))
    pair = pairs[5]
    np.testing.assert_array_equal(pair.servo[0], episode.servo_q[5])
    np.testing.assert_array_equal(pair.servo[3], episode.servo_command[5])
    np.testing.assert_array_equal(pair.outgoing, episode.action[5:8])
    np.testing.assert_array_equal(pair.target, episode.action[8:12])
    np.testing.assert_array_equal(pair.history, episode.action[3:5])
    last = pairs[-1]  # r = 8: target cycles 11..14, past the end -> the last action held
    np.testing.assert_array_equal(last.target, episode.action[[11, 11, 11, 11]])
    np.testing.assert_array_equal(pairs[0].history, np.repeat(episode.servo_q[:1], 2, axis=0))


def test_parallel_generation_is_in_seed_order(tmp_path):
    seeds = [5, 1, 4, 2]
    parallel = generate_episodes(make_synthetic_episode, seeds, workers=2, progress=False)
    assert [e.seed for e in parallel] == seeds
    serial = generate_episodes(make_synthetic_episode, seeds, workers=1, progress=False)
    for a, b in zip(parallel, serial):
        np.testing.assert_array_equal(a.action, b.action)


def test_bad_datasets_name_the_file(tmp_path):
    with pytest.raises(DatasetError, match="info.json: missing"):
        load_dataset(tmp_path / "absent")
    root = write_dataset(tmp_path / "ds", [make_synthetic_episode(0)], robot="panda", fps=20.0)
    (root / "data" / "chunk-000" / "episode_000000.parquet").write_bytes(b"not parquet")
    with pytest.raises(DatasetError, match="episode_000000.parquet: cannot read episode 0"):
        load_dataset(root)
    broken = make_synthetic_episode(1)
    broken.action[2, 0] = np.nan
    with pytest.raises(DatasetError, match="action has non-finite"):
        write_dataset(tmp_path / "bad", [broken], robot="panda", fps=20.0)


def test_one_scene_is_demonstrated_under_several_instructions():
    from bicpo_wbc.episodes import make_expert_episode, make_scene_instruction_episode

    own, first, second = (make_scene_instruction_episode((5, v)) for v in (0, 1, 2))
    reference = make_expert_episode(5)
    assert own.instruction == reference.instruction and np.array_equal(own.action, reference.action)
    for variant in (first, second):  # the same start, another draw of the instruction
        np.testing.assert_array_equal(variant.objects[0], own.objects[0])
        np.testing.assert_array_equal(variant.state[0], own.state[0])
    assert len({own.instruction, first.instruction, second.instruction}) > 1
    assert all(e.success and e.seed == 5 for e in (own, first, second))
