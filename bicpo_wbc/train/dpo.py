"""Reference-relative Flow-DPO (eq:dpo, eq:total_loss) for BICPO-VLA and the host policies, and
the chosen-only SFT baseline.

For a pair (A+, A-) of same-condition candidates (bicpo_wbc.train.candidates) and a frozen copy
of the policy as reference,

    Delta   = [E(A-) - E(A+)] - [E_ref(A-) - E_ref(A+)]                      eq:dpo
    L_pref  = -q log sigmoid(beta Delta)                                     eq:dpo
    L       = L_pref + lambda_+ E(A+) + lambda_rep L_replay                  eq:total_loss

with every energy the mean over `energy_draws` (tau, noise) draws, the same draws for A+ and A-,
the policy and the reference. L_replay is the policy's own training loss on a batch of
demonstration pairs.

Where the energies are scored. The draws' flow times are the ones the policy's sampler visits
(`ChunkPolicy.sampling_times`: BICPO-VLA's two Euler steps read its expert at tau = 1 and 1/2,
a host's n steps at 1, 1 - 1/n, ..., 1/n), not tau ~ U(0, 1): a preference scored where the
sampler never reads the network does not move the chunks it produces. Two candidates of one
request start from different noises but are nearly the same chunk at tau = 1, so their energies
differ mostly at the later steps.

The support weight. At Delta = 0 the preference term pulls E(A+) down and E(A-) up with the same
weight q beta / 2 (the derivative of -q log sigmoid(beta Delta)). Two candidates of one request
are close, so raising E(A-) raises E(A+) with it: with lambda_+ below q beta / 2 the preferred
chunk loses support and the sampler drifts off both candidates. lambda_+ = None takes
mean(q) beta / 2 over the pairs (`support_weight`), so that the energy of the pair as a whole
cannot rise at the start of training.

Where in the chunk. J_cont (eq:cont_cost) reads the first entries the chunk executes at the
handoff; the energy is a mean over all H entries, of which the handoff holds a small share.
`DPOConfig.handoff_window` scores every energy of the preference and support terms on the first
entries from the handoff on (waypoint weights, `ChunkPolicy.energy`; for BICPO-VLA the Haar
coefficients that span them, (c_0, d_0) for a window of 2), so the preference moves the part of
the chunk the cost ranks; the replay loss keeps the whole chunk.

Energy normalization. Every E is the policy's native `ChunkPolicy.energy`: a MEAN over the
chunk's H d_a elements of the squared velocity error (BicpoVLA: eq:energy, the mean of its two
stage energies, each a mean over its elements). beta multiplies a difference of such per-element
means, so beta Delta = 1 at a per-element shift of 1/beta relative to the reference, whatever H
and d_a are. Measure the reference's scale E_s as the mean of PreferencePairs.preferred_energy
and rejected_energy, scored at the same flow times as DPO's draws (`train_dpo` checks that they
are), and set beta ~ 1 / E_s: beta Delta = 1 where the relative shift is one mean energy.

What is trained (dpo_parameters):
- BicpoVLA: only P_psi, W_g and the expert's self-attention, MLPs and head
  (`continuation_parameters()`), or with `DPOConfig.trains = "handoff"` only P_psi and W_g
  (`handoff_parameters()`, the pathway through which the handoff enters); the semantic pathway, the rest of the expert (how it reads the
  behavior condition), the Haar transform (no parameters) and the reference are frozen. The
  rollout is not part of the policy (its handoff features are recorded inputs).
- FlowMatchingPolicy, LegatoPolicy, RTCSampler (its host): the velocity network only, with the
  host's native energy and conditioning; the context encoder, the host's reading of instruction
  and history, stays frozen like BICPO's semantic pathway. Nothing of BICPO-VLA is attached.
Everything else has requires_grad False during training (restored afterwards) and the optimizer
holds only those parameters.

Shapes: P pairs per batch, D energy draws, H chunk length, d_a action dimension.
"""

from __future__ import annotations

import copy
import dataclasses
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from bicpo_wbc.errors import BicpoError
from bicpo_wbc.train.batches import Pairs
from bicpo_wbc.train.candidates import PreferencePairs, cycled_taus
from bicpo_wbc.train.requests import RequestBuffer
from policies.base import ChunkPolicy, PolicyBatch
from policies.bicpo_vla import BicpoVLA
from policies.flow_matching import FlowMatchingPolicy
from policies.legato import LegatoPolicy
from policies.rtc import RTCSampler


class DPOError(BicpoError, ValueError):
    """A bad DPO configuration, input or run (unknown policy kind, mismatched data, non-finite loss)."""


#: BICPO-VLA's scopes of DPO and SFT (`DPOConfig.trains`, `dpo_parameters`).
DPO_SCOPES = ("continuation", "handoff")


@dataclass(frozen=True)
class DPOConfig:
    """DPO and SFT settings.

    Attributes:
        beta: the inverse temperature on Delta, a difference of per-element MEAN energies (see the
            module docstring for the default 10).
        lambda_plus: lambda_+, the weight of E(A+) (keeps the preferred chunk supported); None:
            the support weight mean(q) beta / 2 of the pairs trained on (`support_weight`).
        lambda_replay: lambda_rep, the weight of the policy's own loss on demonstration pairs;
            0 runs without replay.
        steps: optimizer updates.
        lr: AdamW learning rate (constant, no weight decay: decay would pull toward zero, not
            toward the reference).
        batch_size: preference pairs per step, and demonstration pairs per replay batch.
        seed: each step s draws its pairs, energy draws and replay batch from a generator seeded
            from (seed, s).
        energy_draws: D, (tau, noise) draws averaged in every energy.
        taus: the flow times of the draws (see `draw_energy_samples`); None: the policy's own
            `sampling_times()`, where its sampler reads the network.
        handoff_window: score every preference and support energy on the handoff window, the
            first `handoff_window` entries the chunk executes from the handoff on
            (`RequestBuffer.handoff_weights`); None: on the whole chunk. The replay loss stays
            the policy's own loss on whole chunks.
        grad_clip: max global gradient norm, or None.
        trains: BICPO-VLA's trained scope (`dpo_parameters`): "continuation" (P_psi, W_g and
            the expert's attention, MLPs and head) or "handoff" (P_psi and W_g alone); the hosts
            have one scope, their velocity network, and refuse "handoff".
        progress: show a tqdm bar.
    """

    beta: float = 10.0
    lambda_plus: float | None = None
    lambda_replay: float = 1.0
    steps: int = 1000
    lr: float = 5e-5
    batch_size: int = 32
    seed: int = 0
    energy_draws: int = 4
    taus: tuple[float, ...] | None = None
    handoff_window: int | None = None
    grad_clip: float | None = 1.0
    trains: str = "continuation"
    progress: bool = True

    def __post_init__(self) -> None:
        if not (np.isfinite(self.beta) and self.beta > 0):
            raise DPOError(f"beta = {self.beta}, expected finite and > 0")
        for name in ("lambda_plus", "lambda_replay"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value >= 0):
                raise DPOError(f"{name} = {value}, expected finite and >= 0")
        if self.lambda_replay is None:
            raise DPOError("lambda_replay = None, expected a finite weight >= 0")
        for name in ("steps", "batch_size", "energy_draws"):
            if getattr(self, name) < 1:
                raise DPOError(f"{name} = {getattr(self, name)}, expected >= 1")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise DPOError(f"lr = {self.lr}, expected finite and > 0")
        if self.taus is not None and not (self.taus and all(0.0 <= t <= 1.0 for t in self.taus)):
            raise DPOError(f"taus = {self.taus}, expected None or a non-empty tuple of flow times in [0, 1]")
        if self.handoff_window is not None and self.handoff_window < 1:
            raise DPOError(f"handoff_window = {self.handoff_window}, expected None or >= 1")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise DPOError(f"grad_clip = {self.grad_clip}, expected > 0 or None")
        if self.trains not in DPO_SCOPES:
            raise DPOError(f"trains = {self.trains!r}, expected one of {', '.join(DPO_SCOPES)}")


# ---------------------------------------------------------------------------------- parameters


def dpo_parameters(policy: ChunkPolicy, trains: str = "continuation") -> list[nn.Parameter]:
    """The parameters DPO and SFT update (see the module docstring): BICPO-VLA's
    continuation_parameters, or with `trains` "handoff" its handoff_parameters (P_psi, W_g).

    Raises:
        DPOError: a policy kind without a defined scope, or a host asked for "handoff".
    """
    if isinstance(policy, BicpoVLA):
        return policy.handoff_parameters() if trains == "handoff" else policy.continuation_parameters()
    if trains != "continuation":
        raise DPOError(f"a {type(policy).__name__} has one DPO scope, its velocity network; got trains {trains!r}")
    if isinstance(policy, RTCSampler):
        return list(policy.host.network.parameters())
    if isinstance(policy, (FlowMatchingPolicy, LegatoPolicy)):
        return list(policy.network.parameters())
    known = "BicpoVLA, FlowMatchingPolicy, LegatoPolicy, RTCSampler"
    raise DPOError(f"no DPO parameter scope for a {type(policy).__name__}; known: {known}")


def frozen_reference(policy: ChunkPolicy) -> ChunkPolicy:
    """A frozen copy of `policy`: deep copy, requires_grad False everywhere, eval mode."""
    reference = copy.deepcopy(policy)
    for parameter in reference.parameters():
        parameter.requires_grad_(False)
    return reference.eval()


@contextmanager
def _training(policy: ChunkPolicy, parameters: list[nn.Parameter]) -> Iterator[None]:
    """Train mode with requires_grad only on `parameters`; flags and mode restored on exit."""
    flags = [(p, p.requires_grad) for p in policy.parameters()]
    mode = policy.training
    trainable = {id(p) for p in parameters}
    for p, _ in flags:
        p.requires_grad_(id(p) in trainable)
    policy.train()
    try:
        yield
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)
        policy.train(mode)


# ---------------------------------------------------------------------------------- batches


@dataclass(frozen=True)
class PairBatch:
    """P preference pairs with their requests.

    Attributes:
        requests: the PolicyBatch (P rows) both candidates of each pair were sampled under.
        preferred, rejected: (P, H, d_a) normalized chunks A+ and A-.
        confidence: (P,) q in (0, 1].
        weights: (P, H) the energies' waypoint weights (the handoff window), or None: the whole
            chunk.
    """

    requests: PolicyBatch
    preferred: torch.Tensor
    rejected: torch.Tensor
    confidence: torch.Tensor
    weights: torch.Tensor | None = None


def pair_batch(
    pairs: PreferencePairs, requests: RequestBuffer, index: np.ndarray, window: int | None = None
) -> PairBatch:
    """The pairs at `index` (P,) with their requests, their energies weighted on the handoff
    window of `window` entries (`RequestBuffer.handoff_weights`; None: the whole chunk)."""
    return PairBatch(
        requests=requests.batch(pairs.request[index]),
        preferred=torch.from_numpy(np.ascontiguousarray(pairs.preferred[index])),
        rejected=torch.from_numpy(np.ascontiguousarray(pairs.rejected[index])),
        confidence=torch.from_numpy(pairs.confidence[index].astype(np.float32)),
        weights=requests.handoff_weights(pairs.request[index], window),
    )


@dataclass(frozen=True)
class EnergyDraws:
    """D shared (tau, noise) draws for P rows: tau (D, P) in [0, 1), noise (D, P, H, d_a)."""

    tau: torch.Tensor
    noise: torch.Tensor


def draw_energy_samples(
    draws: int, like: torch.Tensor, generator: torch.Generator, taus: tuple[float, ...]
) -> EnergyDraws:
    """D draws for chunks shaped like `like` (P, H, d_a): tau cycled over `taus` from a random
    offset per row (cycled_taus), noise ~ N(0, I)."""
    offsets = torch.randint(len(taus), (like.shape[0],), generator=generator)
    tau = cycled_taus(taus, draws, offsets).to(like.dtype)
    return EnergyDraws(tau=tau, noise=torch.randn((draws, *like.shape), generator=generator, dtype=like.dtype))


def support_weight(confidence: np.ndarray, beta: float) -> float:
    """lambda_+ = mean(q) beta / 2: the weight with which the preference term pulls E(A+) down
    at Delta = 0 (see the module docstring)."""
    return float(np.mean(confidence)) * beta / 2.0


def mean_energy(
    policy: ChunkPolicy, condition, chunk: torch.Tensor, draws: EnergyDraws, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """E(chunk | condition) (P,): the native energy (a per-element mean, waypoints weighted by
    `weights` (P, H) when given) averaged over the draws."""
    energies = [policy.energy(condition, chunk, tau, noise, weights) for tau, noise in zip(draws.tau, draws.noise)]
    return torch.stack(energies).mean(dim=0)


# ---------------------------------------------------------------------------------- objective


@dataclass(frozen=True)
class LossTerms:
    """One step's objective.

    Attributes:
        total: the scalar that is minimized (eq:total_loss; for SFT, E(A+) + lambda_rep replay).
        preference: scalar L_pref, mean over the pairs (eq:dpo); None for SFT.
        preferred_energy: scalar mean E(A+).
        replay: scalar L_replay (0 without replay).
        delta: (P,) Delta per pair, detached; None for SFT.
    """

    total: torch.Tensor
    preference: torch.Tensor | None
    preferred_energy: torch.Tensor
    replay: torch.Tensor
    delta: torch.Tensor | None


def preference_delta(
    policy: ChunkPolicy, reference: ChunkPolicy, batch: PairBatch, draws: EnergyDraws
) -> tuple[torch.Tensor, torch.Tensor]:
    """(Delta (P,), E(A+) (P,)): the policy's preference change relative to the reference at
    shared draws (eq:dpo); Delta is exactly 0 where the policy equals the reference."""
    condition = policy.condition(batch.requests)
    plus = mean_energy(policy, condition, batch.preferred, draws, batch.weights)
    minus = mean_energy(policy, condition, batch.rejected, draws, batch.weights)
    with torch.no_grad():
        reference_condition = reference.condition(batch.requests)
        reference_plus = mean_energy(reference, reference_condition, batch.preferred, draws, batch.weights)
        reference_minus = mean_energy(reference, reference_condition, batch.rejected, draws, batch.weights)
    delta = (minus - plus) - (reference_minus - reference_plus)  # eq:dpo: Delta_theta
    return delta, plus


def preference_loss(delta: torch.Tensor, confidence: torch.Tensor, beta: float) -> torch.Tensor:
    """L_pref = mean over pairs of -q log sigmoid(beta Delta) (eq:dpo); q log 2 at Delta = 0."""
    return -(confidence * F.logsigmoid(beta * delta)).mean()  # eq:dpo


def _replay(policy: ChunkPolicy, replay: PolicyBatch | None, generator: torch.Generator | None) -> torch.Tensor:
    if replay is None:
        return torch.zeros(())
    return policy.loss(replay, generator=generator)


def dpo_terms(
    policy: ChunkPolicy,
    reference: ChunkPolicy,
    batch: PairBatch,
    draws: EnergyDraws,
    config: DPOConfig,
    replay: PolicyBatch | None = None,
    generator: torch.Generator | None = None,
) -> LossTerms:
    """L = L_pref + lambda_+ E(A+) + lambda_rep L_replay (eq:total_loss) on one batch; `replay`
    (demonstration pairs with targets) and `generator` (its loss noise) are used when given.
    config.lambda_plus must be set (train_dpo resolves None to `support_weight`)."""
    if config.lambda_plus is None:
        raise DPOError("dpo_terms needs config.lambda_plus; train_dpo sets it from the pairs (support_weight)")
    delta, plus = preference_delta(policy, reference, batch, draws)
    preference = preference_loss(delta, batch.confidence, config.beta)
    replay_loss = _replay(policy, replay, generator)
    total = preference + config.lambda_plus * plus.mean() + config.lambda_replay * replay_loss  # eq:total_loss
    return LossTerms(total, preference, plus.mean(), replay_loss, delta.detach())


def sft_terms(
    policy: ChunkPolicy,
    batch: PairBatch,
    draws: EnergyDraws,
    config: DPOConfig,
    replay: PolicyBatch | None = None,
    generator: torch.Generator | None = None,
) -> LossTerms:
    """The chosen-only SFT objective E(A+) + lambda_rep L_replay: the native flow loss on the
    preferred chunks, the same replay as DPO; the rejected chunks are not used."""
    plus = mean_energy(policy, policy.condition(batch.requests), batch.preferred, draws, batch.weights).mean()
    replay_loss = _replay(policy, replay, generator)
    return LossTerms(plus + config.lambda_replay * replay_loss, None, plus, replay_loss, None)


# ---------------------------------------------------------------------------------- training


def _check_data(pairs: PreferencePairs, requests: RequestBuffer, replay_pairs: Pairs | None, config: DPOConfig) -> None:
    if len(pairs) == 0:
        raise DPOError("the preference pair set is empty")
    if int(pairs.request.max()) >= len(requests) or int(pairs.request.min()) < 0:
        raise DPOError(f"pairs refer to requests {pairs.request.min()}..{pairs.request.max()}, "
                       f"but the buffer holds {len(requests)}")  # fmt: skip
    if pairs.preferred.shape[1:] != requests.prefix.shape[1:]:
        raise DPOError(f"pair chunks {pairs.preferred.shape[1:]}, but requests' chunks {requests.prefix.shape[1:]}")
    if config.lambda_replay > 0 and replay_pairs is None:
        raise DPOError(f"lambda_replay = {config.lambda_replay} needs replay_pairs (demonstrations), got None")


def energy_times(policy: ChunkPolicy, pairs: PreferencePairs, config: DPOConfig) -> tuple[float, ...]:
    """The flow times of the draws: config.taus, or the policy's sampling_times().

    Raises:
        DPOError: the pairs' reference energies (and so a beta taken from them) were scored at
            other flow times (their meta["energy_taus"]).
    """
    taus = tuple(float(t) for t in (policy.sampling_times() if config.taus is None else config.taus))
    scored = pairs.meta.get("energy_taus")
    if scored is not None and tuple(float(t) for t in scored) != taus:
        raise DPOError(f"the pairs' energies were scored at tau = {tuple(scored)}, but DPO draws tau = {taus}: "
                       "beta from those energies would be on another scale; sample the candidates at these taus")  # fmt: skip
    return taus


def check_energy_window(pairs: PreferencePairs, config: DPOConfig) -> None:
    """Raise DPOError unless the pairs' reference energies (and so a beta taken from them) were
    scored on config.handoff_window (their meta["energy_window"]; absent: the whole chunk)."""
    scored = pairs.meta.get("energy_window")
    if scored != config.handoff_window:
        raise DPOError(f"the pairs' energies were scored on the handoff window {scored}, but DPO scores "
                       f"{config.handoff_window}: beta from those energies would be on another scale")  # fmt: skip


#: One step's objective from its pair batch, energy draws, replay batch (or None) and generator.
StepLoss = Callable[[PairBatch, EnergyDraws, Optional[PolicyBatch], torch.Generator], LossTerms]


def _fit(
    policy: ChunkPolicy,
    pairs: PreferencePairs,
    requests: RequestBuffer,
    replay_pairs: Pairs | None,
    config: DPOConfig,
    step_loss: StepLoss,
    name: str,
    on_step: Callable[[int, LossTerms], None] | None,
) -> ChunkPolicy:
    """The shared loop: per step s, a generator seeded from (seed, s) draws the pair batch, the
    energy draws and the replay batch (and its loss noise); AdamW on dpo_parameters only."""
    _check_data(pairs, requests, replay_pairs, config)
    taus = energy_times(policy, pairs, config)
    check_energy_window(pairs, config)
    parameters = dpo_parameters(policy, config.trains)
    use_replay = replay_pairs is not None and config.lambda_replay > 0
    with _training(policy, parameters):
        optimizer = torch.optim.AdamW(parameters, lr=config.lr, weight_decay=0.0)
        bar = tqdm(range(config.steps), desc=f"{name} {type(policy).__name__}", disable=not config.progress)
        for step in bar:
            seed = int(np.random.SeedSequence([config.seed, step]).generate_state(1)[0])
            generator = torch.Generator().manual_seed(seed)
            index = torch.randint(len(pairs), (config.batch_size,), generator=generator).numpy()
            batch = pair_batch(pairs, requests, index, config.handoff_window)
            draws = draw_energy_samples(config.energy_draws, batch.preferred, generator, taus)
            replay = replay_pairs.sampler()(generator, config.batch_size) if use_replay else None
            terms = step_loss(batch, draws, replay, generator)
            if not torch.isfinite(terms.total):
                raise DPOError(f"{name} loss is {terms.total.item()} at step {step}")
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            if config.grad_clip is not None:
                nn.utils.clip_grad_norm_(parameters, config.grad_clip)
            optimizer.step()
            bar.set_postfix(loss=f"{terms.total.item():.4g}")
            if on_step is not None:
                on_step(step, terms)
    return policy


def train_dpo(
    policy: ChunkPolicy,
    pairs: PreferencePairs,
    requests: RequestBuffer,
    replay_pairs: Pairs | None,
    config: DPOConfig = DPOConfig(),
    *,
    on_step: Callable[[int, LossTerms], None] | None = None,
) -> ChunkPolicy:
    """Fine-tune `policy` in place by reference-relative Flow-DPO (eq:total_loss) against a frozen
    copy of itself taken here; returns it. `replay_pairs` are demonstration pairs for L_replay
    (None only with lambda_replay = 0); config.lambda_plus None is the pairs' support_weight;
    `on_step(step, terms)` sees every step's LossTerms. Save the result with
    bicpo_wbc.runtime.bundle.save_bundle."""
    reference = frozen_reference(policy)
    if config.lambda_plus is None and len(pairs):
        config = dataclasses.replace(config, lambda_plus=support_weight(pairs.confidence, config.beta))

    def step_loss(batch, draws, replay, generator):
        return dpo_terms(policy, reference, batch, draws, config, replay, generator)

    return _fit(policy, pairs, requests, replay_pairs, config, step_loss, "DPO", on_step)


def train_sft(
    policy: ChunkPolicy,
    pairs: PreferencePairs,
    requests: RequestBuffer,
    replay_pairs: Pairs | None,
    config: DPOConfig = DPOConfig(),
    *,
    on_step: Callable[[int, LossTerms], None] | None = None,
) -> ChunkPolicy:
    """The chosen-only SFT baseline: the same pairs, parameters, steps, batches, draws and
    replay as train_dpo, minimizing sft_terms (E(A+) + lambda_rep L_replay); in place, returns
    `policy`. beta and lambda_plus are not used."""

    def step_loss(batch, draws, replay, generator):
        return sft_terms(policy, batch, draws, config, replay, generator)

    return _fit(policy, pairs, requests, replay_pairs, config, step_loss, "SFT", on_step)


@torch.no_grad()
def evaluate_delta(
    policy: ChunkPolicy,
    reference: ChunkPolicy,
    pairs: PreferencePairs,
    requests: RequestBuffer,
    *,
    draws: int = 16,
    seed: int = 0,
    batch_size: int = 64,
    taus: tuple[float, ...] | None = None,
    window: int | None = None,
) -> np.ndarray:
    """Delta (P,) of every pair (eq:dpo) at `draws` seeded draws at flow times `taus` (None: the
    policy's sampling_times()), energies on the handoff window of `window` entries (None: the
    whole chunk): > 0 where the policy prefers A+ more than the reference does (a higher
    relative likelihood of the preferred chunk)."""
    taus = policy.sampling_times() if taus is None else taus
    generator = torch.Generator().manual_seed(seed)
    deltas = []
    for start in range(0, len(pairs), batch_size):
        batch = pair_batch(pairs, requests, np.arange(start, min(start + batch_size, len(pairs))), window)
        shared = draw_energy_samples(draws, batch.preferred, generator, taus)
        delta, _ = preference_delta(policy, reference, batch, shared)
        deltas.append(delta.double().numpy())
    return np.concatenate(deltas)
