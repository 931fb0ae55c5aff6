"""BICPO-VLA: Haar coordinates, ordered generation, conditioning, ablations, encoders."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from policies.base import PolicyBatch
from policies.bicpo_vla import (
    BicpoConfig,
    BicpoConfigError,
    BicpoVLA,
    HaarTransform,
    PolicyInputError,
    TimeSplit,
    haar_matrix,
)
from policies.bicpo_vla.behavior import VisualSelector
from policies.encoders import EncoderError, ImageTokenizer, ObjectTokenizer, WordTokenizer, masked_mean

TINY = BicpoConfig(
    d_model=32, n_heads=2, horizon=8, action_dim=3, n_channels=2, d_v=5, d_p=4, d_l=16, vocab_size=12,
    history=6, memory_slots=4, mamba_layers=1, d_state=8, expert_layers=2,
)  # fmt: skip


pytestmark = pytest.mark.usefixtures("one_thread")


def make_batch(
    config: BicpoConfig, generator: torch.Generator, batch: int = 4, steps: int = 3, objects: int = 3, words: int = 4
) -> PolicyBatch:
    """A random, unpadded PolicyBatch for `config`."""
    b, t, n = batch, steps, objects
    g = generator
    visual = torch.rand(b, t, n, config.d_v, generator=g)  # frames in [0, 1], or object features
    return PolicyBatch(
        instruction=torch.randint(2, config.vocab_size, (b, words), generator=g),
        instruction_mask=torch.ones(b, words, dtype=torch.bool),
        visual=visual,
        visual_mask=torch.ones(b, t, n, dtype=torch.bool),
        proprio=torch.randn(b, t, config.d_p, generator=g),
        executed=torch.randn(b, t, config.n_channels, generator=g),
        history_mask=torch.ones(b, t, dtype=torch.bool),
        handoff=torch.randn(b, config.handoff_dim, generator=g),
        target=torch.randn(b, config.horizon, config.action_dim, generator=g),
    )


def make_model(config: BicpoConfig = TINY, seed: int = 0) -> BicpoVLA:
    torch.manual_seed(seed)
    return BicpoVLA(config)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def sample(model: BicpoVLA, batch: PolicyBatch, noise_seed: int = 7) -> torch.Tensor:
    with torch.no_grad():
        return model.sample(model.condition(batch), generator=gen(noise_seed))


# --------------------------------------------------------------------------- Haar coordinates


def test_haar_matrix_is_orthogonal_and_matches_the_pair_formula():
    w = haar_matrix(8)
    torch.testing.assert_close(w @ w.T, torch.eye(8, dtype=torch.float64), rtol=0, atol=1e-15)
    a = torch.randn(2, 8, 3, generator=gen())
    c, d = HaarTransform(8)(a)
    torch.testing.assert_close(c, (a[:, 0::2] + a[:, 1::2]) / math.sqrt(2))
    torch.testing.assert_close(d, (a[:, 0::2] - a[:, 1::2]) / math.sqrt(2))


@pytest.mark.parametrize("horizon", [2, 16, 64])
def test_haar_reconstruction_is_exact_in_float32(horizon):
    transform = HaarTransform(horizon)
    a = 10 * torch.randn(5, horizon, 7, generator=gen())
    c, d = transform(a)
    assert c.shape == d.shape == (5, horizon // 2, 7)
    assert (transform.inverse(c, d) - a).abs().max() <= 1e-6 * a.abs().max()
    assert not any(name == "matrix" for name in transform.state_dict())  # fixed, not checkpointed


@pytest.mark.parametrize("horizon", [2, 16, 64])
@pytest.mark.parametrize("transform_type", [HaarTransform, TimeSplit])
def test_chunk_transforms_are_exact_in_float64(horizon, transform_type):
    transform = transform_type(horizon)
    a = 10 * torch.randn(5, horizon, 7, generator=gen(), dtype=torch.float64)
    c, d = transform(a)
    assert c.dtype == d.dtype == torch.float64
    assert (transform.inverse(c, d) - a).abs().max() <= 1e-14 * a.abs().max()
    transform.double()  # a float64 model keeps the exact matrix, not the float32 one cast up
    assert (transform.inverse(*transform(a)) - a).abs().max() <= 1e-14 * a.abs().max()
    if transform_type is HaarTransform:
        torch.testing.assert_close(c, (a[:, 0::2] + a[:, 1::2]) / math.sqrt(2), rtol=0, atol=1e-13)


@pytest.mark.parametrize("horizon", [0, 1, 7])
def test_odd_horizon_raises(horizon):
    with pytest.raises(ValueError, match=f"horizon={horizon}"):
        HaarTransform(horizon)
    with pytest.raises(BicpoConfigError, match=f"horizon={horizon}"):
        BicpoConfig(horizon=horizon)


def test_time_split_halves_the_time_axis():
    a = torch.randn(2, 6, 3, generator=gen())
    c, d = TimeSplit(6)(a)
    torch.testing.assert_close(c, a[:, :3], rtol=0, atol=0)
    torch.testing.assert_close(d, a[:, 3:], rtol=0, atol=0)


# --------------------------------------------------------------------------- model


def test_shapes_of_condition_sample_energy_and_loss():
    model, batch = make_model(), make_batch(TINY, gen())
    cond = model.condition(batch)
    d = TINY.d_model
    assert cond.context.shape == (4, 3, d) and cond.context_mask.shape == (4, 3)
    assert cond.behavior.shape == cond.memory.shape == cond.handoff.shape == (4, d)
    assert cond.prior.shape == (4, 8, 3) and cond.prior_scaffold.shape == cond.prior_residual.shape == (4, 4, 3)
    chunk = model.sample(cond, generator=gen())
    assert chunk.shape == (4, 8, 3) and torch.isfinite(chunk).all()
    energy = model.energy(cond, chunk, torch.rand(4, generator=gen()), torch.randn(4, 8, 3, generator=gen()))
    assert energy.shape == (4,) and (energy >= 0).all()
    losses = model.losses(batch, generator=gen())
    assert losses.total.shape == () and torch.isclose(losses.total, losses.struct + TINY.lambda_prior * losses.prior)


def test_energy_of_a_sample_at_tau_one_with_its_noise_is_zero():
    # At tau = 1 both stages see exactly what inference saw, so the sample's own noise and chunk
    # give a zero flow error: energy and sampling condition the residual stage the same way.
    model, batch = make_model(), make_batch(TINY, gen())
    with torch.no_grad():
        cond = model.condition(batch)
        noise = torch.randn(4, 8, 3, generator=gen(3))
        chunk = model.sample(cond, noise=noise)
        energy = model.energy(cond, chunk, torch.ones(4), noise)
        other = model.energy(cond, chunk.flip(1), torch.ones(4), noise)
    assert energy.max() < 1e-10
    assert (other > 1e-3).all()


def test_one_sampling_step_is_the_papers_two_expert_evaluations():
    model, batch = make_model(), make_batch(TINY, gen())
    g = model.generator
    with torch.no_grad():
        cond = model.condition(batch)
        eps_c, eps_d = torch.randn(2, 4, 4, 3, generator=gen(3))
        c_hat = eps_c - g.scaffold_velocity(eps_c, torch.ones(4), cond)  # eq:coarse_stage
        d_hat = eps_d - g.residual_velocity(c_hat, eps_d, torch.ones(4), cond)  # eq:detail_stage
        c_one, d_one = g.generate(eps_c, eps_d, cond, 1)
        c_three, _ = g.generate(eps_c, eps_d, cond, 3)
    assert torch.equal(c_one, c_hat) and torch.equal(d_one, d_hat)
    assert (c_three - c_one).abs().max() > 1e-4


def test_sampling_steps_integrate_both_stages_along_the_flow_path(monkeypatch):
    # With the exact velocities v* = eps - y (eq:flow_path) every Euler step count lands on the
    # data, and the residual stage sees the scaffold's clean estimate at every step: C*.
    model = make_model()
    g = model.generator
    scaffold, residual, eps_c, eps_d = torch.randn(4, 2, 4, 3, generator=gen(5))
    seen = []
    monkeypatch.setattr(g, "expert_inputs", lambda tau, cond: None)
    monkeypatch.setattr(g, "scaffold_velocity", lambda x, tau, cond, inputs: eps_c - scaffold)
    monkeypatch.setattr(g, "residual_velocity", lambda c, x, tau, cond, inputs: seen.append((c, tau)) or eps_d - residual)
    c, d = g.generate(eps_c, eps_d, None, 5)
    torch.testing.assert_close(c, scaffold)
    torch.testing.assert_close(d, residual)
    assert [round(float(tau[0]), 6) for _, tau in seen] == [1.0, 0.8, 0.6, 0.4, 0.2]
    for estimate, _ in seen:
        torch.testing.assert_close(estimate, scaffold)


def test_sampling_steps_come_from_the_config_and_must_be_positive():
    with pytest.raises(BicpoConfigError, match="sampling_steps"):
        dataclasses.replace(TINY, sampling_steps=0)
    batch = make_batch(TINY, gen())
    one, four = make_model(), make_model(dataclasses.replace(TINY, sampling_steps=4))
    calls = []
    four.generator.expert.register_forward_hook(lambda *args: calls.append(1))
    assert not torch.equal(sample(one, batch), sample(four, batch))
    assert len(calls) == 8  # two expert evaluations per step


def test_W_g_is_the_only_zero_initialized_parameter_and_hides_the_handoff():
    model, batch = make_model(), make_batch(TINY, gen())
    zero = [n for n, p in model.named_parameters() if p.ndim >= 2 and not p.any()]
    assert zero == ["generator.W_g.weight"]
    moved = dataclasses.replace(batch, handoff=batch.handoff + 5 * torch.randn(batch.handoff.shape, generator=gen(1)))
    torch.testing.assert_close(sample(model, batch), sample(model, moved), rtol=0, atol=0)
    with torch.no_grad():
        model.generator.W_g.weight.normal_()
    assert not torch.allclose(sample(model, batch), sample(model, moved))


def test_residual_loss_puts_no_gradient_into_the_scaffold_path():
    model, batch = make_model(), make_batch(TINY, gen())
    flow = model.losses(batch, generator=gen()).flow
    residual = flow.residual_error.sum()
    assert torch.autograd.grad(residual, flow.scaffold_estimate, retain_graph=True, allow_unused=True) == (None,)
    assert torch.autograd.grad(residual, model.generator.e_C, retain_graph=True, allow_unused=True) == (None,)
    (to_estimate,) = torch.autograd.grad(flow.scaffold_error.sum(), model.generator.e_C, retain_graph=True)
    assert to_estimate.abs().sum() > 0  # the scaffold path itself is trained by the scaffold loss


def pad(batch: PolicyBatch, g: torch.Generator, words: int = 3, objects: int = 2, steps: int = 2) -> PolicyBatch:
    """The same requests with garbage padding: instruction and objects on the right, history on
    the left, all masked out."""
    b, t, n, dv = batch.visual.shape

    def left(x: torch.Tensor) -> torch.Tensor:
        return torch.cat([100 * torch.randn(b, steps, *x.shape[2:], generator=g), x], dim=1)

    visual = torch.cat([batch.visual, 1e3 * torch.randn(b, t, objects, dv, generator=g)], dim=2)
    visual_mask = torch.cat([batch.visual_mask, torch.zeros(b, t, objects, dtype=torch.bool)], dim=2)
    return dataclasses.replace(
        batch,
        instruction=torch.cat([batch.instruction, torch.randint(0, 12, (b, words), generator=g)], dim=1),
        instruction_mask=torch.cat([batch.instruction_mask, torch.zeros(b, words, dtype=torch.bool)], dim=1),
        visual=left(visual),
        visual_mask=torch.cat([torch.zeros(b, steps, n + objects, dtype=torch.bool), visual_mask], dim=1),
        proprio=left(batch.proprio),
        executed=left(batch.executed),
        history_mask=torch.cat([torch.zeros(b, steps, dtype=torch.bool), batch.history_mask], dim=1),
    )


@pytest.mark.parametrize("pool", ["attention", "mean"])
@pytest.mark.parametrize("entry", ["visual_query", "query_fusion", "memory_fusion"])
def test_padding_does_not_change_the_output(entry, pool):
    config = dataclasses.replace(TINY, instruction_entry=entry, visual_pool=pool)
    model, batch = make_model(config), make_batch(config, gen())
    with torch.no_grad():
        model.generator.W_g.weight.normal_()
    padded = pad(batch, gen(5))
    with torch.no_grad():
        a, b = model.condition(batch), model.condition(padded)
    for name in ("behavior", "memory", "prior", "handoff"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(sample(model, batch), sample(model, padded), rtol=1e-5, atol=1e-5)


def test_object_rows_padded_in_some_samples_only_are_masked_and_trailing_padding_is_left_out():
    model, batch = make_model(), make_batch(TINY, gen(), objects=3)
    with torch.no_grad():
        model.generator.W_g.weight.normal_()
    b, t, n, dv = batch.visual.shape
    visual = torch.cat([batch.visual, 1e3 * torch.randn(b, t, 2, dv, generator=gen(4))], dim=2)
    visual_mask = torch.cat([batch.visual_mask, torch.zeros(b, t, 2, dtype=torch.bool)], dim=2)
    visual_mask[0, :, n:] = True  # sample 0 has five objects: the last rows stay in the batch
    padded = dataclasses.replace(batch, visual=visual, visual_mask=visual_mask)
    unused = visual_mask.clone()
    unused[0, :, n:] = False  # the two rows padding in every sample
    with torch.no_grad():
        a, c = model.condition(batch), model.condition(padded)
        trailing = model.condition(dataclasses.replace(padded, visual_mask=unused))
    assert c.context.shape[1] == n + 2 and trailing.context.shape[1] == n
    for name in ("behavior", "memory", "prior"):
        torch.testing.assert_close(getattr(a, name)[1:], getattr(c, name)[1:], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(getattr(a, name), getattr(trailing, name), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(a.behavior[0], c.behavior[0], atol=1e-3)  # its two more objects are read


def test_an_empty_instruction_or_scene_gives_finite_outputs():
    model, batch = make_model(), make_batch(TINY, gen())
    instruction_mask, visual_mask = batch.instruction_mask.clone(), batch.visual_mask.clone()
    instruction_mask[0] = False
    visual_mask[1, -1] = False
    empty = dataclasses.replace(batch, instruction_mask=instruction_mask, visual_mask=visual_mask)
    assert torch.isfinite(sample(model, empty)).all()
    assert torch.isfinite(model.loss(empty, generator=gen()))


@pytest.mark.slow
def test_overfit_drives_the_structured_loss_down_an_order_of_magnitude():
    model, batch = make_model(), make_batch(dataclasses.replace(TINY), gen(), batch=8)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)

    def struct() -> float:
        with torch.no_grad():
            return model.losses(batch, generator=gen(123)).struct.item()

    before, g, steps = struct(), gen(1), 200
    for step in range(steps):
        optimizer.param_groups[0]["lr"] = 3e-3 * 0.5 * (1 + math.cos(math.pi * step / steps))
        loss = model.loss(batch, generator=g)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert struct() < before / 10


def test_determinism_under_a_fixed_seed():
    batch = make_batch(TINY, gen())
    a, b = make_model(seed=3), make_model(seed=3)
    torch.testing.assert_close(sample(a, batch), sample(b, batch), rtol=0, atol=0)
    torch.testing.assert_close(a.loss(batch, generator=gen(2)), b.loss(batch, generator=gen(2)), rtol=0, atol=0)
    assert not torch.equal(sample(a, batch, noise_seed=1), sample(a, batch, noise_seed=2))
    assert not torch.equal(sample(a, batch), sample(make_model(seed=4), batch))


def test_parameter_groups_are_disjoint_and_name_the_continuation_path():
    model = make_model()
    semantic = {id(p) for p in model.semantic_parameters()}
    continuation = {id(p) for p in model.continuation_parameters()}
    assert semantic and continuation and not semantic & continuation
    assert id(model.generator.W_g.weight) in continuation
    assert {id(p) for p in model.handoff.parameters()} <= continuation
    assert {id(p) for p in model.history.parameters()} | {id(p) for p in model.prior.parameters()} <= semantic
    frozen_expert = {id(p) for p in model.generator.expert.blocks[0].cross_attn.parameters()}
    assert not frozen_expert & (semantic | continuation)
    pathway = {id(p) for p in model.handoff_parameters()}
    assert pathway == {id(p) for p in model.handoff.parameters()} | {id(model.generator.W_g.weight)}
    assert pathway < continuation


def test_input_errors_name_the_problem():
    model, batch = make_model(), make_batch(TINY, gen())
    with pytest.raises(PolicyInputError, match="handoff is None"):
        model.condition(dataclasses.replace(batch, handoff=None))
    with pytest.raises(PolicyInputError, match=r"batch.proprio has shape \(4, 3, 5\)"):
        model.condition(dataclasses.replace(batch, proprio=torch.zeros(4, 3, 5)))
    with pytest.raises(PolicyInputError, match="target is None"):
        model.loss(dataclasses.replace(batch, target=None))
    with pytest.raises(PolicyInputError, match=r"history_mask\[:, -1\]"):
        model.condition(dataclasses.replace(batch, history_mask=torch.zeros(4, 3, dtype=torch.bool)))
    with pytest.raises(PolicyInputError, match=r"noise has shape \(4, 7, 3\)"):
        model.sample(model.condition(batch), noise=torch.zeros(4, 7, 3))


# --------------------------------------------------------------------------- ablations


def count_expert_calls(model: BicpoVLA, batch: PolicyBatch) -> int:
    calls = []
    handle = model.generator.expert.register_forward_hook(lambda *_: calls.append(1))
    sample(model, batch)
    handle.remove()
    return len(calls)


def test_without_haar_the_first_half_comes_from_the_scaffold_stage_alone():
    batch = make_batch(TINY, gen())
    for use_haar in (True, False):
        model = make_model(dataclasses.replace(TINY, use_haar=use_haar))
        assert count_expert_calls(model, batch) == 2
        noise = torch.randn(4, 8, 3, generator=gen())
        changed = noise.clone()
        changed[:, 4:] += 1.0  # only the second half in time
        with torch.no_grad():
            cond = model.condition(batch)
            a, b = model.sample(cond, noise=noise), model.sample(cond, noise=changed)
        assert torch.equal(a[:, :4], b[:, :4]) == (not use_haar)
        assert isinstance(model.transform, HaarTransform if use_haar else TimeSplit)


def test_without_handoff_the_output_ignores_the_handoff_features():
    model = make_model(dataclasses.replace(TINY, use_handoff=False))
    assert model.handoff is None
    with torch.no_grad():
        model.generator.W_g.weight.normal_()
    batch = make_batch(TINY, gen())
    without = dataclasses.replace(batch, handoff=None)
    torch.testing.assert_close(sample(model, batch), sample(model, without), rtol=0, atol=0)


def instruction_effect(model: BicpoVLA, batch: PolicyBatch) -> dict[str, bool]:
    """Which parts of the condition change when the instruction changes."""
    other = dataclasses.replace(batch, instruction=(batch.instruction - 2 + 1) % (TINY.vocab_size - 2) + 2)
    with torch.no_grad():
        a, b = model.condition(batch), model.condition(other)
    names = ("context", "behavior", "memory", "prior")
    return {name: not torch.allclose(getattr(a, name), getattr(b, name)) for name in names}


@pytest.mark.parametrize(
    ("entry", "routing", "expected"),
    [
        ("visual_query", True, {"context": True, "behavior": True, "memory": True, "prior": True}),
        ("visual_query", False, {"context": False, "behavior": False, "memory": False, "prior": False}),
        ("query_fusion", True, {"context": False, "behavior": True, "memory": True, "prior": True}),
        ("memory_fusion", True, {"context": False, "behavior": False, "memory": True, "prior": True}),
    ],
)
def test_instruction_entry_decides_where_language_reaches(entry, routing, expected):
    config = dataclasses.replace(TINY, instruction_entry=entry, instruction_routing=routing)
    model = make_model(config)
    assert (model.router is not None) == (entry == "visual_query" and routing)
    assert (model.language is not None) == (entry != "visual_query" or routing)
    assert instruction_effect(model, make_batch(config, gen())) == expected


def named_object_task(g: torch.Generator, batch: int = 64, objects: int = 4, colors: int = 4):
    """Scenes of differently colored objects at random xy, features [xy; one-hot color]
    (B, 1, N, 2 + colors); a one-word instruction naming one object's color (B,); the target is
    that object's xy (B, 2)."""
    color = torch.stack([torch.randperm(colors, generator=g)[:objects] for _ in range(batch)])
    xy = torch.rand(batch, objects, 2, generator=g) * 2 - 1
    features = torch.cat([xy, torch.nn.functional.one_hot(color, colors).float()], dim=-1)[:, None]
    named = torch.randint(0, objects, (batch,), generator=g)
    rows = torch.arange(batch)
    return features, color[rows, named], xy[rows, named]


@pytest.mark.parametrize("pool", ["attention", "mean"])
def test_only_the_selector_reads_out_the_named_objects_position(pool):
    """Which object the instruction names is a match between a word and an object's color: the
    selector's instruction-reading queries learn it in a few hundred steps; the masked mean has
    blurred the objects together before the instruction can pick one."""
    torch.manual_seed(0)
    d = 32
    embed, words, head = torch.nn.Linear(6, d), torch.nn.Embedding(4, d), torch.nn.Linear(d, 2)
    selector = VisualSelector(d, n_heads=2, n_queries=1)
    modules = torch.nn.ModuleList([embed, words, head, selector])

    def predict(features, word):
        tokens, language = embed(features), words(word)[:, None]
        mask = torch.ones(tokens.shape[:3], dtype=torch.bool)
        if pool == "attention":
            pooled = selector(tokens, mask, language, torch.ones(len(word), 1, dtype=torch.bool))
        else:
            pooled = torch.relu(masked_mean(tokens, mask) + language)
        return head(pooled[:, 0])

    optimizer = torch.optim.Adam(modules.parameters(), lr=3e-3)
    g = gen(1)
    for _ in range(300):
        features, word, target = named_object_task(g)
        loss = (predict(features, word) - target).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    features, word, target = named_object_task(gen(2), batch=512)
    with torch.no_grad():
        error = (predict(features, word) - target).square().mean().item()
    if pool == "attention":
        assert error < 0.01
    else:
        assert error > 0.1  # xy is uniform on [-1, 1]^2: guessing gives 1/3 per axis


def test_grounding_loss_trains_the_selector_toward_the_named_objects():
    config = dataclasses.replace(TINY, lambda_ground=1.0)
    model, batch = make_model(config), make_batch(config, gen())
    referents = torch.tensor([[0, 2], [1, -1], [-1, -1], [2, 0]])
    labelled = dataclasses.replace(batch, referents=referents)
    losses = model.losses(labelled, generator=gen(3))
    assert losses.ground > 0
    torch.testing.assert_close(losses.total, losses.struct + losses.prior + losses.ground)
    torch.testing.assert_close(model.losses(batch, generator=gen(3)).ground, torch.zeros(()))
    (grad,) = torch.autograd.grad(losses.ground, model.history.visual.queries)
    assert grad.abs().sum() > 0
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(30):
        loss = model.losses(labelled, generator=gen(4)).ground
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        condition, language = model._condition(batch)
        logits = model.history.visual.selection_logits(
            condition.context, condition.context_mask, language, batch.instruction_mask
        )
    named = referents >= 0
    assert logits.argmax(-1)[named].tolist() == referents[named].tolist()


def test_image_path_runs_end_to_end():
    config = dataclasses.replace(TINY, visual_encoder="image", image_size=16, image_grid=2, d_v=3 * 16 * 16)
    model, batch = make_model(config), make_batch(config, gen(), objects=2)
    cond = model.condition(batch)
    assert cond.context.shape == (4, 2 * 4, TINY.d_model)
    model.loss(batch, generator=gen()).backward()
    with pytest.raises(BicpoConfigError, match="d_v=24"):
        dataclasses.replace(config, d_v=24)


# --------------------------------------------------------------------------- encoders


def test_word_tokenizer_lowercases_splits_and_round_trips():
    tok = WordTokenizer(["pick", "the", "red", "Block", "red"])
    assert tok.words == ("pick", "the", "red", "block") and tok.vocab_size == 6
    ids, mask = tok.encode(["Pick the RED block!", "pick-up the cube"])
    assert ids.tolist() == [[2, 3, 4, 5], [2, 1, 3, 1]]
    assert mask.all()
    ids, mask = tok.encode(["the"], length=3)
    assert ids.tolist() == [[3, 0, 0]] and mask.tolist() == [[True, False, False]]
    assert WordTokenizer.from_json(tok.to_json()).words == tok.words
    assert WordTokenizer.from_texts(["Open the drawer", "close the drawer"]).words == ("open", "the", "drawer", "close")
    with pytest.raises(EncoderError, match="length=1"):
        tok.encode(["pick the"], length=1)
    with pytest.raises(EncoderError, match="'two words'"):
        WordTokenizer(["two words"])


def test_object_tokenizer_makes_one_token_per_object():
    assert ObjectTokenizer(d_v=24, d_model=8)(torch.randn(2, 3, 4, 24)).shape == (2, 3, 4, 8)


def test_image_tokenizer_makes_a_grid_of_tokens():
    tokenizer = ImageTokenizer(d_model=16, image_size=64, grid=4)
    assert tokenizer(torch.rand(2, 3, 64, 64)).shape == (2, 16, 16)
    with pytest.raises(EncoderError, match=r"\(2, 3, 32, 32\)"):
        tokenizer(torch.rand(2, 3, 32, 32))


# ------------------------------------------------------------------------------ the Mamba block


def _scan_by_steps(x, dt, b, c, a):
    """The selective scan written as its recurrence, one step at a time (autograd through it)."""
    h, ys = x.new_zeros(x.shape[0], x.shape[-1], b.shape[-1]), []
    for t in range(x.shape[1]):
        h = torch.exp(dt[:, t, :, None] * a) * h + (dt[:, t, :, None] * b[:, t, None, :]) * x[:, t, :, None]
        ys.append((h * c[:, t, None, :]).sum(-1))
    return torch.stack(ys, 1)


def test_the_selective_scan_and_its_backward_follow_the_recurrence():
    from policies.bicpo_vla.mamba import selective_scan

    g = gen(3)
    B, T, D, N = 3, 5, 6, 4
    inputs = [torch.randn(B, T, D, generator=g), torch.rand(B, T, D, generator=g), torch.randn(B, T, N, generator=g),
              torch.randn(B, T, N, generator=g), -torch.rand(D, N, generator=g)]  # fmt: skip
    inputs = [x.double().requires_grad_() for x in inputs]
    inputs[1].data[:, :2] = 0.0  # dt = 0: padded steps carry the state over
    assert torch.autograd.gradcheck(selective_scan, inputs)
    weights = torch.randn(B, T, D, generator=g, dtype=torch.float64)
    y, y_ref = selective_scan(*inputs), _scan_by_steps(*inputs)
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    grads = torch.autograd.grad((y * weights).sum(), inputs)
    for got, want in zip(grads, torch.autograd.grad((y_ref * weights).sum(), inputs)):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


def test_the_mamba_block_convolves_causally_with_its_conv_weights():
    from policies.bicpo_vla.mamba import MambaBlock

    torch.manual_seed(0)
    block = MambaBlock(16, d_state=4, expand=2, d_conv=4).double()
    x = torch.randn(3, 6, 32, dtype=torch.float64)
    reference = block.conv(x.transpose(1, 2))[..., :6].transpose(1, 2)  # padded both sides, look-ahead dropped
    torch.testing.assert_close(block._causal_conv(x), reference, rtol=1e-12, atol=1e-12)
    changed = x.clone()
    changed[:, 4:] += 1.0
    assert torch.equal(block._causal_conv(changed)[:, :4], block._causal_conv(x)[:, :4])  # no look-ahead


def test_each_distinct_instruction_is_encoded_once_and_read_by_every_sample_that_has_it():
    model = make_model()
    ids = torch.tensor([[3, 4, 5, 0], [6, 7, 0, 0], [3, 4, 5, 0], [3, 4, 5, 0]])
    mask = ids != 0
    mask[3, 2] = False  # the same ids under another mask are another instruction
    calls = []
    model.language.register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    with torch.no_grad():
        got = model._language(ids, mask)
        want = model.language_norm(model.W_l(model.language(ids, mask)))
    assert calls == [3, 4]
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)


def test_coefficient_weights_give_each_coefficient_the_waypoints_it_spans():
    window = torch.zeros(1, 8)
    window[0, :2] = 1.0  # waypoints 0-1
    haar = HaarTransform(8).coefficient_weights(window)
    np.testing.assert_allclose(haar.numpy(), [[1, 0, 0, 0, 1, 0, 0, 0]], atol=1e-6)  # c_0 and d_0
    np.testing.assert_allclose(TimeSplit(8).coefficient_weights(window).numpy(), window.numpy())
    odd = torch.zeros(1, 8)
    odd[0, 1] = 1.0  # a lone waypoint shares its pair's coefficients by half
    np.testing.assert_allclose(HaarTransform(8).coefficient_weights(odd).numpy(), [[0.5, 0, 0, 0, 0.5, 0, 0, 0]], atol=1e-6)
    equal = HaarTransform(8).coefficient_weights(torch.ones(2, 8))
    np.testing.assert_allclose(equal.numpy(), np.ones((2, 8)), atol=1e-6)
