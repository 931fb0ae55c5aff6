"""The pi0.5-style flow-matching host: shapes, seeds, checkpoints, overfitting, time convention."""

import json
import subprocess
import sys
from dataclasses import asdict, replace

import pytest
import torch
from safetensors.torch import load_file, save_file

from policies.context import ContextError
from policies.flow_matching import (
    FlowMatchingConfig,
    FlowMatchingError,
    FlowMatchingPolicy,
    euler_sample,
    euler_taus,
    flow_path,
    sample_tau,
)
from policy_batches import random_batch, small_config

pytestmark = pytest.mark.usefixtures("one_thread")


def build(seed: int = 0, **overrides) -> FlowMatchingPolicy:
    torch.manual_seed(seed)
    return FlowMatchingPolicy(small_config(**overrides))


@pytest.mark.parametrize("object_tokens", [True, False])
def test_shapes(object_tokens):
    policy = build(object_tokens=object_tokens)
    c = policy.config
    batch = random_batch(c, batch_size=3, L=5, N_v=4)
    condition = policy.condition(batch)
    S = 1 + 5 + 4 * object_tokens + 2 * c.history
    assert condition.tokens.shape == (3, S, c.d_model)
    assert condition.mask.shape == (3, S)
    chunk = policy.sample(condition, generator=torch.Generator().manual_seed(1))
    assert chunk.shape == (3, c.H, c.d_a)
    energy = policy.energy(condition, batch.target, torch.rand(3), torch.randn(3, c.H, c.d_a))
    assert energy.shape == (3,)
    loss = policy.loss(batch)
    assert loss.shape == () and torch.isfinite(loss)


@pytest.mark.parametrize("object_tokens", [True, False])
def test_only_object_tokens_tell_which_object_has_which_features(object_tokens):
    """Swapping two objects' colors keeps the scene's mean token; only the request step's own
    tokens show the change."""
    policy = build(object_tokens=object_tokens)
    batch = random_batch(policy.config, batch_size=2, N_v=3)
    batch = replace(batch, visual_mask=torch.ones_like(batch.visual_mask), history_mask=torch.ones_like(batch.history_mask))
    swapped = batch.visual.clone()
    swapped[:, :, 0, 3:], swapped[:, :, 1, 3:] = batch.visual[:, :, 1, 3:], batch.visual[:, :, 0, 3:]
    with torch.no_grad():
        a = policy.condition(batch).tokens
        b = policy.condition(replace(batch, visual=swapped)).tokens
    assert torch.allclose(a, b, atol=1e-5) != object_tokens


def test_shorter_history_and_full_padding_stay_finite():
    policy = build()
    batch = random_batch(policy.config, T=1)
    padded = replace(batch, history_mask=torch.zeros_like(batch.history_mask),
                     instruction_mask=torch.zeros_like(batch.instruction_mask),
                     visual_mask=torch.zeros_like(batch.visual_mask))
    for b in (batch, padded):
        assert torch.isfinite(policy.sample(policy.condition(b))).all()


def test_bad_inputs_name_the_value():
    with pytest.raises(FlowMatchingError, match="d_model = 30"):
        small_config(d_model=30, heads=4)
    with pytest.raises(FlowMatchingError, match="tau_schedule = 'cosine'"):
        small_config(tau_schedule="cosine")
    policy = build()
    batch = random_batch(policy.config)
    with pytest.raises(ContextError, match=r"visual has shape \(4, 3, 4, 5\)"):
        policy.condition(replace(batch, visual=batch.visual[..., :5]))
    with pytest.raises(ContextError, match="token ids span"):
        policy.condition(replace(batch, instruction=batch.instruction + 100))
    condition = policy.condition(batch)
    with pytest.raises(FlowMatchingError, match=r"noise has shape \(4, 7, 3\)"):
        policy.sample(condition, noise=torch.randn(4, 7, 3))
    with pytest.raises(FlowMatchingError, match="batch.target is None"):
        policy.loss(replace(batch, target=None))


def test_determinism_under_a_fixed_seed():
    a, b = build(seed=3), build(seed=3)
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), name
    batch = random_batch(a.config)
    ca, cb = a.condition(batch), b.condition(batch)
    sa = a.sample(ca, generator=torch.Generator().manual_seed(7))
    sb = b.sample(cb, generator=torch.Generator().manual_seed(7))
    assert torch.equal(sa, sb)
    assert not torch.equal(sa, a.sample(ca, generator=torch.Generator().manual_seed(8)))
    la = a.loss(batch, generator=torch.Generator().manual_seed(5))
    assert torch.equal(la, b.loss(batch, generator=torch.Generator().manual_seed(5)))


def test_checkpoint_round_trip(tmp_path):
    policy = build(tau_schedule="beta")
    save_file(policy.state_dict(), tmp_path / "model.safetensors")
    (tmp_path / "config.json").write_text(json.dumps(asdict(policy.config)))
    torch.manual_seed(99)
    loaded = FlowMatchingPolicy(FlowMatchingConfig(**json.loads((tmp_path / "config.json").read_text())))
    loaded.load_state_dict(load_file(tmp_path / "model.safetensors"))
    assert loaded.config == policy.config
    batch = random_batch(policy.config)
    noise = torch.randn(4, policy.config.H, policy.config.d_a)
    expected = policy.sample(policy.condition(batch), noise=noise)
    assert torch.equal(loaded.sample(loaded.condition(batch), noise=noise), expected)
    g = lambda: torch.Generator().manual_seed(2)  # noqa: E731
    assert torch.equal(policy.loss(batch, generator=g()), loaded.loss(batch, generator=g()))


def test_overfits_a_small_batch():
    policy = build()
    batch = random_batch(policy.config, batch_size=4)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(100):
        loss = policy.loss(batch, generator=torch.Generator().manual_seed(0))  # the same tau and noise
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_energy_is_the_flow_matching_loss_per_sample():
    policy = build()
    batch = random_batch(policy.config)
    condition = policy.condition(batch)
    tau, noise = torch.rand(4), torch.randn_like(batch.target)
    x = (1 - tau[:, None, None]) * batch.target + tau[:, None, None] * noise
    expected = ((policy.velocity(x, tau, condition) - (noise - batch.target)) ** 2).mean(dim=(1, 2))
    torch.testing.assert_close(policy.energy(condition, batch.target, tau, noise), expected)


def test_euler_steps_run_from_noise_to_data():
    """tau = 1 is noise, tau = 0 data: integrating the exact target field eps - y lands on y."""
    assert euler_taus(4) == [1.0, 0.75, 0.5, 0.25]
    y, eps = torch.randn(2, 8, 3), torch.randn(2, 8, 3)
    torch.testing.assert_close(flow_path(y, eps, torch.ones(2)), eps)
    torch.testing.assert_close(euler_sample(lambda x, tau: eps - y, eps, 10), y)


def test_tau_schedules():
    g = torch.Generator().manual_seed(0)
    uniform = sample_tau("uniform", 20000, generator=g, device="cpu")
    beta = sample_tau("beta", 20000, generator=g, device="cpu")
    assert 0 <= uniform.min() and uniform.max() < 1 and abs(uniform.mean() - 0.5) < 0.01
    # 1 - s + s u with u ~ Beta(1.5, 1): mean 1 - s + s * 0.6, weighted toward noise (tau -> 1)
    assert 0.001 <= beta.min() and beta.max() <= 1 and abs(beta.mean() - (0.001 + 0.999 * 0.6)) < 0.01


def test_policies_import_no_robot_controller_or_system_code():
    code = ("import sys, policies.flow_matching, policies.rtc, policies.legato, policies.context; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in {'robots', 'controllers', 'bicpo_wbc'}); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
