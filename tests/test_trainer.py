"""The shared trainer: seeding, validation, safetensors checkpoints, resume, and DDP on 2 CPUs.

Run as a script under torchrun, this file is also the DDP worker:
    torchrun --standalone --nproc_per_node 2 tests/test_trainer.py OUT_DIR
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import safetensors.torch
import torch

from policies.bicpo_vla import BicpoConfig, BicpoVLA
from policies.trainer import CheckpointError, Trainer, TrainerConfig, TrainerError, load_checkpoint, save_checkpoint

sys.path.insert(0, str(Path(__file__).parent))
from test_bicpo_vla import make_batch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NANO = BicpoConfig(
    d_model=16, n_heads=2, horizon=4, action_dim=2, n_channels=2, d_v=4, d_p=3, d_l=8, vocab_size=10,
    history=3, memory_slots=2, mamba_layers=1, d_state=4, expert_layers=1,
)  # fmt: skip


pytestmark = pytest.mark.usefixtures("one_thread")


def nano(config: BicpoConfig = NANO, seed: int = 0) -> BicpoVLA:
    torch.manual_seed(seed)
    return BicpoVLA(config)


def batches(generator: torch.Generator, batch_size: int):
    return make_batch(NANO, generator, batch=batch_size, steps=2, objects=2, words=3)


def run_config(tmp_path: Path | None = None, **overrides) -> TrainerConfig:
    settings = dict(steps=6, lr=3e-3, batch_size=4, log_every=2, val_every=3, checkpoint_every=3, progress=False)
    return TrainerConfig(out_dir=None if tmp_path is None else str(tmp_path), **{**settings, **overrides})


def parameters(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path):
    config = dataclasses.replace(NANO, use_haar=False, instruction_entry="memory_fusion")
    policy = nano(config)
    with torch.no_grad():
        policy.generator.W_g.weight.normal_()
    path = save_checkpoint(policy, tmp_path / "ckpt")
    loaded = load_checkpoint(path, BicpoVLA)
    assert loaded.config == config
    batch = make_batch(config, torch.Generator().manual_seed(0), steps=2, objects=2)
    with torch.no_grad():
        a = policy.sample(policy.condition(batch), generator=torch.Generator().manual_seed(1))
        b = loaded.sample(loaded.condition(batch), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert json.loads((path / "config.json").read_text())["policy_class"] == "BicpoVLA"


def test_load_errors_name_the_file(tmp_path):
    path = save_checkpoint(nano(), tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="missing/config.json: no such checkpoint file"):
        load_checkpoint(tmp_path / "missing", BicpoVLA)

    meta = json.loads((path / "config.json").read_text())
    (path / "config.json").write_text(json.dumps({**meta, "config": {**meta["config"], "d_model": 32}}))
    with pytest.raises(CheckpointError, match="model.safetensors: weights do not match BicpoVLA"):
        load_checkpoint(path, BicpoVLA)
    (path / "config.json").write_text(json.dumps({**meta, "config": {**meta["config"], "width": 3}}))
    with pytest.raises(CheckpointError, match=r"config.json: fields \['width'\] are not in BicpoConfig"):
        load_checkpoint(path, BicpoVLA)
    (path / "config.json").write_text(json.dumps({**meta, "config": {**meta["config"], "horizon": 5}}))
    with pytest.raises(CheckpointError, match="BicpoConfig rejects the stored config: horizon=5"):
        load_checkpoint(path, BicpoVLA)
    (path / "config.json").write_text(json.dumps({**meta, "policy_class": "Legato"}))
    with pytest.raises(CheckpointError, match="holds a 'Legato' checkpoint, not 'BicpoVLA'"):
        load_checkpoint(path, BicpoVLA)
    (path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json: not a readable JSON file"):
        load_checkpoint(path, BicpoVLA)

    (path / "config.json").write_text(json.dumps(meta))
    (path / "model.safetensors").write_bytes(b"\x00" * 12)
    with pytest.raises(CheckpointError, match="model.safetensors: not a readable safetensors file"):
        load_checkpoint(path, BicpoVLA)


def test_training_logs_validates_and_writes_checkpoints(tmp_path):
    val = [batches(torch.Generator().manual_seed(100 + i), 4) for i in range(2)]
    config = run_config(tmp_path, steps=30, log_every=10, val_every=15, checkpoint_every=15)
    trainer = Trainer(nano(), batches, val, config)
    first = trainer.validate()
    history = trainer.fit()
    losses = [r["loss"] for r in history if "loss" in r]
    vals = [r["val_loss"] for r in history if "val_loss" in r]
    assert [r["step"] for r in history if "loss" in r] == [10, 20, 30] and len(vals) == 2
    assert vals[-1] < first and losses[-1] < losses[0]
    assert len((tmp_path / "log.jsonl").read_text().splitlines()) == len(history)
    assert sorted(p.name for p in tmp_path.glob("step_*")) == ["step_0000015", "step_0000030"]
    for name in ("model.safetensors", "config.json", "optimizer.safetensors", "trainer.json"):
        assert (tmp_path / "step_0000030" / name).is_file()


def test_same_seed_same_run_and_a_new_seed_a_new_run():
    a = Trainer(nano(), batches, config=run_config(steps=3))
    b = Trainer(nano(), batches, config=run_config(steps=3))
    c = Trainer(nano(), batches, config=run_config(steps=3, seed=1))
    for trainer in (a, b, c):
        trainer.fit()
    assert_same(parameters(a.policy), parameters(b.policy))
    assert not torch.equal(a.policy.generator.e_C, c.policy.generator.e_C)


@pytest.mark.parametrize("data", ["callable", "list"])
def test_resume_continues_exactly_like_the_uninterrupted_run(tmp_path, data):
    items = [batches(torch.Generator().manual_seed(i), 4) for i in range(4)]  # re-iterated
    source = batches if data == "callable" else items
    straight = Trainer(nano(), source, config=run_config(tmp_path, steps=6))
    straight.fit()  # writes step_0000003 on the way, as a run that later crashed would
    resumed = Trainer(nano(seed=9), source, config=run_config(steps=6), resume_from=tmp_path / "step_0000003")
    assert resumed.step == 3
    resumed.fit()
    assert_same(parameters(straight.policy), parameters(resumed.policy))
    assert_same(straight.optimizer.state_dict()["state"][0], resumed.optimizer.state_dict()["state"][0])


def test_resume_rejects_another_config_and_missing_optimizer_state(tmp_path):
    Trainer(nano(), batches, config=run_config(tmp_path, steps=1)).fit()
    checkpoint = tmp_path / "step_0000001"
    with pytest.raises(CheckpointError, match=r"config differs from the policy's in \['use_handoff'\]"):
        Trainer(nano(dataclasses.replace(NANO, use_handoff=False)), batches, resume_from=checkpoint)
    (checkpoint / "optimizer.safetensors").unlink()
    with pytest.raises(CheckpointError, match="optimizer.safetensors: no such checkpoint file"):
        Trainer(nano(), batches, resume_from=checkpoint)


def test_a_one_shot_iterator_that_runs_out_is_an_error():
    items = iter([batches(torch.Generator().manual_seed(i), 4) for i in range(2)])
    with pytest.raises(TrainerError, match="ran out after 2 batches"):
        Trainer(nano(), items, config=run_config(steps=3)).fit()


@pytest.mark.slow
def test_ddp_two_processes_end_with_identical_parameters(tmp_path):
    path = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    command = [*torchrun, __file__, str(tmp_path)]
    done = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [safetensors.torch.load_file(str(tmp_path / f"rank{r}.safetensors")) for r in (0, 1)]
    data = [ranks[r].pop("first_target") for r in (0, 1)]
    initial = [ranks[r].pop("initial_e_C") for r in (0, 1)]
    assert not torch.equal(*data), "both ranks trained on the same batches"
    assert not torch.equal(*initial), "both ranks started from the same weights, so DDP's broadcast went untested"
    assert_same(*ranks)
    assert not torch.equal(ranks[0]["generator.e_C"], initial[0])  # trained
    assert (tmp_path / "run" / "step_0000003" / "model.safetensors").is_file()


def ddp_worker(out: Path) -> None:
    """One rank: different initial weights per rank (DDP must broadcast rank 0's), per-rank data."""
    rank = int(os.environ["RANK"])
    torch.set_num_threads(1)
    policy = nano(seed=rank)
    initial = policy.generator.e_C.detach().clone()
    seen = []

    def data(generator: torch.Generator, batch_size: int):
        batch = batches(generator, batch_size)
        seen.append(batch.target)
        return batch

    Trainer(policy, data, config=run_config(out / "run", steps=3, log_every=1)).fit()
    tensors = {**parameters(policy), "first_target": seen[0], "initial_e_C": initial}
    safetensors.torch.save_file({k: v.contiguous() for k, v in tensors.items()}, str(out / f"rank{rank}.safetensors"))


if __name__ == "__main__":
    ddp_worker(Path(sys.argv[1]))
