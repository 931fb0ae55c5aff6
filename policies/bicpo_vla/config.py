"""BicpoConfig: sizes, input layout and ablation switches of BICPO-VLA."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from policies.errors import PolicyError


class BicpoConfigError(PolicyError, ValueError):
    """An inconsistent BicpoConfig; the message names the field and the bad value."""


@dataclass(frozen=True)
class BicpoConfig:
    """BICPO-VLA configuration.

    Sizes:
        d_model: width of every token and state (d).
        n_heads: attention heads (d_model divisible by it).
        horizon: chunk length H (even: the Haar transform pairs steps).
        action_dim: d_a, one action's size.
        n_channels: n, command channels of the robot; the handoff features have d_h = 6n.
        d_v: floats per visual token in `PolicyBatch.visual` (24 for the simulator's object
            tokens, see `policies.encoders`; 3 * image_size^2 for flattened frames).
        d_p: proprioception size per history step.
        d_l: language feature width before W_l.
        vocab_size: instruction vocabulary size (<pad>, <unk> included).
        history: T, the number of history steps the model is built for (inputs may be shorter).
        memory_slots: learned behavior-memory slots attended beside the history's states.
        mamba_layers, d_state, expand, d_conv: the causal Mamba history encoder.
        expert_layers: transformer blocks of the shared flow expert F_theta.
        visual_pool: how the history encoder makes one vector of a step's routed visual tokens:
            "attention" (VisualSelector: visual_queries queries, which read the instruction under
            the visual-query entry, attend over the tokens) or "mean" (their masked mean, which
            blurs the objects together before the instruction can pick one).
        visual_queries: the selector's queries (at least the number of objects an instruction
            names: a target and a destination).

    Inputs:
        visual_encoder: "objects" (per-object float vectors, see `policies.encoders`) or "image"
            (`PolicyBatch.visual` (B, T, N_cam, 3 * S * S) holds each camera's flattened CHW RGB
            frame in [0, 1], S = image_size; each frame becomes image_grid^2 tokens).

    Training:
        lambda_prior: weight of the prior loss beside L_struct.
        lambda_ground: weight of the grounding loss: the cross-entropy of the visual selector's
            query j over the request step's tokens against the j-th object the instruction names
            (`PolicyBatch.referents`). Not in the paper's objective: the instruction-to-object
            binding is otherwise learned only through the chunk loss, too slowly for small
            training budgets (docs/NOTES.md). 0 trains without it.
        tau_alpha: flow times are drawn tau ~ Beta(tau_alpha, 1), which for tau_alpha > 1 favors
            the noisy end (tau = 1) where inference evaluates the expert.

    Inference:
        sampling_steps: Euler steps from tau = 1 to 0, both stages stepped together (each step
            two expert evaluations, `OrderedGenerator.generate`). 1 is the paper's inference:
            two evaluations from noise at tau = 1 (eq:coarse_stage, eq:detail_stage).

    Ablations:
        use_haar: False generates in original coordinates: the scaffold stage makes the chunk's
            first H/2 steps and the residual stage its last H/2 (W_H = identity); same two expert
            evaluations.
        use_handoff: False sets g_k = 0 (no handoff projector is built).
        instruction_entry: where the instruction enters the behavior pathway: "visual_query"
            routes visual tokens through it before history fusion (eq:visual_query);
            "query_fusion" adds the pooled instruction to every step of the history encoder's
            input instead; "memory_fusion" adds it only to the memory query (so to m_r and mu_r).
        instruction_routing: with instruction_entry "visual_query", False skips eq:visual_query,
            leaving the policy blind to the instruction; the other entries never route.
    """

    d_model: int = 128
    n_heads: int = 4
    horizon: int = 16
    action_dim: int = 10
    n_channels: int = 8
    d_v: int = 24
    d_p: int = 16
    d_l: int = 64
    vocab_size: int = 64
    history: int = 8
    memory_slots: int = 16
    mamba_layers: int = 2
    d_state: int = 16
    expand: int = 2
    d_conv: int = 4
    expert_layers: int = 2
    visual_pool: Literal["attention", "mean"] = "attention"
    visual_queries: int = 2
    visual_encoder: Literal["objects", "image"] = "objects"
    image_size: int = 64
    image_grid: int = 4
    lambda_prior: float = 1.0
    lambda_ground: float = 0.1
    tau_alpha: float = 1.5
    sampling_steps: int = 1
    use_haar: bool = True
    use_handoff: bool = True
    instruction_entry: Literal["visual_query", "query_fusion", "memory_fusion"] = "visual_query"
    instruction_routing: bool = True

    def __post_init__(self) -> None:
        if self.horizon < 2 or self.horizon % 2:
            raise BicpoConfigError(f"horizon={self.horizon}: the Haar transform needs an even chunk length >= 2")
        if self.d_model % self.n_heads or self.d_model % 2:
            raise BicpoConfigError(f"d_model={self.d_model} must be even and divisible by n_heads={self.n_heads}")
        if self.d_l % self.n_heads:
            raise BicpoConfigError(f"d_l={self.d_l} is not divisible by n_heads={self.n_heads}")
        if self.instruction_entry not in ("visual_query", "query_fusion", "memory_fusion"):
            raise BicpoConfigError(
                f"instruction_entry={self.instruction_entry!r} is not one of visual_query, query_fusion, memory_fusion"
            )
        if self.visual_pool not in ("attention", "mean"):
            raise BicpoConfigError(f"visual_pool={self.visual_pool!r} is not 'attention' or 'mean'")
        if self.visual_encoder not in ("objects", "image"):
            raise BicpoConfigError(f"visual_encoder={self.visual_encoder!r} is not 'objects' or 'image'")
        if self.visual_encoder == "image" and self.d_v != 3 * self.image_size**2:
            s = self.image_size
            raise BicpoConfigError(f"d_v={self.d_v}: flattened {s}x{s} RGB frames need d_v={3 * s**2}")
        positive = ("action_dim", "n_channels", "d_v", "d_p", "vocab_size", "history", "memory_slots", "visual_queries")
        for name in (*positive, "mamba_layers", "expert_layers", "sampling_steps"):
            if getattr(self, name) < 1:
                raise BicpoConfigError(f"{name}={getattr(self, name)} must be >= 1")
        if self.tau_alpha <= 0 or self.lambda_prior < 0 or self.lambda_ground < 0:
            raise BicpoConfigError(
                f"tau_alpha={self.tau_alpha} must be > 0, lambda_prior={self.lambda_prior} and "
                f"lambda_ground={self.lambda_ground} >= 0"
            )

    @property
    def handoff_dim(self) -> int:
        """d_h = 6n: [h_{r+k}; dh] with h = [q; v; a] (eq:handoff)."""
        return 6 * self.n_channels

    @property
    def language_used(self) -> bool:
        """Whether the instruction enters the model at all."""
        return self.instruction_entry != "visual_query" or self.instruction_routing
