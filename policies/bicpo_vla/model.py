"""BicpoVLA: the ChunkPolicy of the paper (eq:visual_query .. eq:energy).

condition(batch) computes chi = (Phi_r, z_r, m_r, mu_r, g_k) once per request; sample() makes a
chunk in two expert evaluations; energy() is the ordered flow energy used by BICPO's DPO; loss()
is L_struct + lambda_prior * prior MSE + lambda_ground * the selector's grounding loss.

Parameter groups (for the DPO stage):
- semantic_parameters(): visual and language encoders, W_l, instruction router, history encoder,
  memory and prior decoder. Frozen during DPO.
- continuation_parameters(): P_psi, W_g, and of the expert its blocks' self-attention and MLPs
  and its output head. Updated during DPO.
- handoff_parameters(): P_psi and W_g alone, the pathway through which the handoff enters the
  chunk; a narrower scope for the warm-up and DPO that leaves the whole expert as imitation
  left it.
- everything else (the expert's input embedding e, W_mu, e_C, e_D, token positions, time and
  behavior conditioning, FiLM layers and cross-attention to Phi_r) is frozen during DPO as well:
  it is how the expert reads the behavior condition, which preference learning must not reopen.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from policies.base import ChunkPolicy, PolicyBatch, check_energy_weights, waypoint_mean
from policies.bicpo_vla.behavior import BehaviorMemory, HistoryEncoder, InstructionRouter, PriorDecoder
from policies.bicpo_vla.config import BicpoConfig
from policies.bicpo_vla.generator import BicpoCondition, FlowTerms, OrderedGenerator
from policies.bicpo_vla.handoff import HandoffProjector
from policies.bicpo_vla.haar import HaarTransform, TimeSplit
from policies.encoders import ImageTokenizer, LanguageEncoder, ObjectTokenizer, masked_mean
from policies.errors import PolicyError
from policies.flow_matching import euler_taus
from policies.selector import VisualSelector, grounding_loss


class PolicyInputError(PolicyError, ValueError):
    """A PolicyBatch, condition or tensor that does not fit the model; the message says which."""


@dataclass(frozen=True)
class BicpoLosses:
    """The training losses of one batch.

    Attributes:
        total: scalar L_struct + lambda_prior * prior + lambda_ground * ground.
        struct: scalar L_struct (eq:struct_loss), as means over elements.
        prior: scalar MSE of mu_r to the target chunk.
        ground: scalar cross-entropy of the visual selector's queries over the request step's
            tokens against the objects the instruction names (0 without referents, or where the
            selector reads no instruction).
        flow: the per-sample flow terms behind L_struct.
    """

    total: torch.Tensor
    struct: torch.Tensor
    prior: torch.Tensor
    ground: torch.Tensor
    flow: FlowTerms


class BicpoVLA(ChunkPolicy):
    """BICPO-VLA: behavior-identified, handoff-conditioned Haar flow policy.

    Args:
        config: sizes, input layout and ablation switches.
    """

    def __init__(self, config: BicpoConfig = BicpoConfig()):
        super().__init__()
        self.config = c = config
        if c.visual_encoder == "objects":
            self.visual_tokens: nn.Module = ObjectTokenizer(c.d_v, c.d_model)
        else:
            self.visual_tokens = ImageTokenizer(c.d_model, c.image_size, c.image_grid)
        self.language = LanguageEncoder(c.vocab_size, c.d_l, c.n_heads) if c.language_used else None
        self.W_l = nn.Linear(c.d_l, c.d_model, bias=False) if c.language_used else None
        self.language_norm = nn.LayerNorm(c.d_model) if c.language_used else None
        routes = c.instruction_entry == "visual_query" and c.instruction_routing
        self.router = InstructionRouter(c.d_model, c.n_heads) if routes else None
        self.history = HistoryEncoder(
            c.d_model,
            c.n_heads,
            c.n_channels,
            c.d_p,
            c.mamba_layers,
            c.d_state,
            c.expand,
            c.d_conv,
            c.visual_pool,
            c.visual_queries,
        )
        self.memory = BehaviorMemory(c.d_model, c.n_heads, c.memory_slots)
        self.prior = PriorDecoder(c.d_model, c.horizon, c.action_dim)
        self.handoff = HandoffProjector(c.n_channels, c.d_model) if c.use_handoff else None
        self.transform = HaarTransform(c.horizon) if c.use_haar else TimeSplit(c.horizon)
        self.generator = OrderedGenerator(c.d_model, c.n_heads, c.expert_layers, c.horizon, c.action_dim)

    def condition(self, batch: PolicyBatch) -> BicpoCondition:
        """chi = (Phi_r, z_r, m_r, mu_r, g_k) for a batch (see BicpoCondition for shapes)."""
        return self._condition(batch)[0]

    def _condition(self, batch: PolicyBatch) -> tuple[BicpoCondition, torch.Tensor | None]:
        """The condition and the instruction features L_b (B, L, d) the selector's queries read
        (None where they read none)."""
        c = self.config
        self._check_batch(batch)
        visual, visual_mask = self._visual(batch)
        pooled = language = None
        if self.language is not None:
            language = self._language(batch.instruction, batch.instruction_mask)
            pooled = masked_mean(language, batch.instruction_mask)
            if self.router is not None:
                visual = self.router(visual, language, batch.instruction_mask)  # eq:visual_query
        read = language if self.router is not None else None
        z, states = self.history(
            visual,
            visual_mask,
            batch.executed,
            batch.proprio,
            batch.history_mask,
            fused=pooled if c.instruction_entry == "query_fusion" else None,
            language=read,
            language_mask=batch.instruction_mask,
        )  # eq:behavior_state
        m = self.memory(z, states, batch.history_mask, fused=pooled if c.instruction_entry == "memory_fusion" else None)
        mu = self.prior(z, m)  # eq:prior
        mu_c, mu_d = self.transform(mu)  # [mu^C; mu^D] = W_H mu_r
        if self.handoff is None:
            g = z.new_zeros(z.shape)
        else:
            g = self.handoff(batch.handoff)  # eq:handoff
        condition = BicpoCondition(
            context=visual[:, -1],
            context_mask=visual_mask[:, -1],
            behavior=z,
            memory=m,
            prior=mu,
            prior_scaffold=mu_c,
            prior_residual=mu_d,
            handoff=g,
        )
        return condition, read

    def _language(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """L_b = LN(L W_l) (B, L, d) of the instructions ids (B, L) with mask (B, L), encoded
        once per distinct instruction of the batch (a suite has a few dozen)."""
        distinct, rows = torch.unique(torch.cat([ids, mask.long()], dim=1), dim=0, return_inverse=True)
        width = ids.shape[1]
        features = self.language(distinct[:, :width], distinct[:, width:].bool())
        return self.language_norm(self.W_l(features))[rows]  # eq:visual_query: L_b = LN(L W_l)

    def _visual(self, batch: PolicyBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Visual tokens (B, T, N', d) and mask (B, T, N'); padded inputs are zeroed first. Object
        rows past the last one real anywhere in the batch (a scene's padding, N' <= N) are left
        out: every attention and pooling over the tokens masks them, so they change nothing."""
        mask = batch.visual_mask
        raw = batch.visual.masked_fill(~mask[..., None], 0.0)
        if isinstance(self.visual_tokens, ObjectTokenizer):
            used = mask.flatten(0, 1).any(0).nonzero()
            rows = int(used.max()) + 1 if len(used) else 1
            return self.visual_tokens(raw[:, :, :rows]), mask[:, :, :rows]
        b, t, n, _ = raw.shape
        s = self.config.image_size
        tokens = self.visual_tokens(raw.reshape(b * t * n, 3, s, s))  # (B T N_cam, P, d)
        p = tokens.shape[1]
        return tokens.reshape(b, t, n * p, -1), mask.repeat_interleave(p, dim=-1)

    def _check_batch(self, batch: PolicyBatch) -> None:
        c = self.config
        b, t = batch.history_mask.shape
        expected = {
            "instruction": (b, batch.instruction.shape[1]),
            "instruction_mask": (b, batch.instruction.shape[1]),
            "visual": (b, t, batch.visual.shape[2], c.d_v),
            "visual_mask": (b, t, batch.visual.shape[2]),
            "proprio": (b, t, c.d_p),
            "executed": (b, t, c.n_channels),
        }
        if c.use_handoff:
            if batch.handoff is None:
                raise PolicyInputError(
                    "batch.handoff is None but use_handoff=True: pass the rolled features [h_{r+k}; dh] "
                    f"(B, {c.handoff_dim}) (at rest: dh = 0)"
                )
            expected["handoff"] = (b, c.handoff_dim)
        for name, shape in expected.items():
            got = tuple(getattr(batch, name).shape)
            if got != shape:
                raise PolicyInputError(f"batch.{name} has shape {got}, expected {shape}")
        if t > c.history:
            raise PolicyInputError(f"the history has T={t} steps, more than config.history={c.history}")
        if not batch.history_mask[:, -1].all():
            raise PolicyInputError("history_mask[:, -1] must be True: the last step is the request cycle")

    def sample(
        self, condition: BicpoCondition, *, noise: torch.Tensor | None = None, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Chunks (B, H, d_a): scaffold, then residual, from noise at tau = 1 in
        config.sampling_steps Euler steps (1: the paper's two expert evaluations);
        A = W_H^T [C^; D^]."""
        shape = self._chunk_shape(condition)
        if noise is None:
            noise = torch.randn(shape, generator=generator, device=condition.prior.device, dtype=condition.prior.dtype)
        self._check_chunk("noise", noise, shape)
        eps_c, eps_d = self.transform(noise)
        c_hat, d_hat = self.generator.generate(eps_c, eps_d, condition, self.config.sampling_steps)
        return self.transform.inverse(c_hat, d_hat)  # eq:detail_stage: A^ = W_H^T [C^, D^]

    def energy(
        self,
        condition: BicpoCondition,
        chunk: torch.Tensor,
        tau: torch.Tensor,
        noise: torch.Tensor,
        weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """E(A | chi) = 1/2 [E^C(C | chi) + E^D(D | C, chi)] (B,) at flow times tau (B,) with noise
        (B, H, d_a), both stages on one (tau, noise) sample (eq:stage_energy, eq:energy). The
        residual stage is conditioned on the chunk's own scaffold C.

        weights: (B, H) waypoint weights or None; each Haar coefficient (a row of C or D) takes
        the weights of the waypoints it spans (`ChunkTransform.coefficient_weights`), so the
        weighted energy is the weighted mean over the H coefficient rows, and equal weights give
        eq:energy (C and D have H/2 rows each)."""
        shape = self._chunk_shape(condition)
        self._check_chunk("chunk", chunk, shape)
        self._check_chunk("noise", noise, shape)
        if tau.shape != (shape[0],):
            raise PolicyInputError(f"tau has shape {tuple(tau.shape)}, expected ({shape[0]},)")
        scaffold, residual = self.transform(chunk)
        eps_c, eps_d = self.transform(noise)
        terms = self.generator.flow_terms(scaffold, residual, eps_c, eps_d, tau, condition, residual_given="scaffold")
        if weights is None:
            return 0.5 * (terms.scaffold_error + terms.residual_error)  # eq:energy
        check_energy_weights(weights, shape[0], shape[1])
        rows = torch.cat([terms.scaffold_velocity_error, terms.residual_velocity_error], dim=1)
        return waypoint_mean(rows, self.transform.coefficient_weights(weights.to(rows.dtype)))

    def _chunk_shape(self, condition: BicpoCondition) -> tuple[int, int, int]:
        return (condition.behavior.shape[0], self.config.horizon, self.config.action_dim)

    @staticmethod
    def _check_chunk(name: str, x: torch.Tensor, shape: tuple[int, int, int]) -> None:
        if tuple(x.shape) != shape:
            raise PolicyInputError(f"{name} has shape {tuple(x.shape)}, expected {shape}")

    def losses(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> BicpoLosses:
        """L_struct, the prior loss and the grounding loss on a batch with `target` (and
        `referents` for grounding); tau ~ Beta(tau_alpha, 1) and noise per sample from
        `generator`. The residual stage is conditioned on sg(C^), the scaffold stage's one-step
        clean estimate at the same tau (equal to inference's C^ at tau = 1)."""
        if batch.target is None:
            raise PolicyInputError("batch.target is None: the training loss needs the demonstrated chunk")
        cond, language = self._condition(batch)
        shape = self._chunk_shape(cond)
        self._check_chunk("batch.target", batch.target, shape)
        device, dtype = batch.target.device, batch.target.dtype
        u = torch.rand(shape[0], generator=generator, device=device, dtype=dtype)
        tau = u ** (1.0 / self.config.tau_alpha)  # inverse CDF of Beta(tau_alpha, 1)
        noise = torch.randn(shape, generator=generator, device=device, dtype=dtype)
        scaffold, residual = self.transform(batch.target)
        eps_c, eps_d = self.transform(noise)
        flow = self.generator.flow_terms(scaffold, residual, eps_c, eps_d, tau, cond, residual_given="estimate")
        struct = 0.5 * (flow.scaffold_error.mean() + flow.residual_error.mean())  # eq:struct_loss
        prior = (cond.prior - batch.target).square().mean()
        ground = self._grounding_loss(cond, language, batch)
        c = self.config
        total = struct + c.lambda_prior * prior + c.lambda_ground * ground
        return BicpoLosses(total=total, struct=struct, prior=prior, ground=ground, flow=flow)

    def _grounding_loss(self, cond: BicpoCondition, language: torch.Tensor | None, batch: PolicyBatch) -> torch.Tensor:
        """Mean cross-entropy (scalar) of selector query j's attention over the request step's
        routed tokens against referent j, over the slots that name an object."""
        selector = self.history.visual
        if batch.referents is None or language is None or not isinstance(selector, VisualSelector):
            return cond.prior.new_zeros(())
        logits = selector.selection_logits(cond.context, cond.context_mask, language, batch.instruction_mask)
        return grounding_loss(logits, batch.referents)

    def loss(self, batch: PolicyBatch, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """L_struct + lambda_prior * prior loss (scalar)."""
        return self.losses(batch, generator=generator).total

    def sampling_times(self) -> tuple[float, ...]:
        """The config.sampling_steps flow times of `sample`, tau = 1 first: both stages are read
        at each (eq:coarse_stage, eq:detail_stage)."""
        return tuple(euler_taus(self.config.sampling_steps))

    def semantic_parameters(self) -> list[nn.Parameter]:
        """Encoders, W_l, router, history encoder, memory, prior decoder (frozen during DPO)."""
        modules = (self.visual_tokens, self.language, self.W_l, self.language_norm, self.router)
        modules += (self.history, self.memory, self.prior)
        return [p for module in modules if module is not None for p in module.parameters()]

    def handoff_parameters(self) -> list[nn.Parameter]:
        """P_psi and W_g: the handoff pathway (eq:handoff and the W_g g_k term of eq:coarse_stage)."""
        modules = (self.handoff, self.generator.W_g)
        return [p for module in modules if module is not None for p in module.parameters()]

    def continuation_parameters(self) -> list[nn.Parameter]:
        """P_psi, W_g, and the expert's self-attention, MLPs and output head (updated by DPO)."""
        expert = self.generator.expert
        modules = [self.handoff, self.generator.W_g, expert.head]
        modules += [m for block in expert.blocks for m in (block.self_attn, block.mlp)]
        return [p for module in modules if module is not None for p in module.parameters()]
