"""The shared flow expert F_theta: a small transformer over the H/2 coefficient tokens.

Each block: self-attention over the tokens, cross-attention to the visual-language context
Phi_r, an MLP; every sub-layer is pre-normed and FiLM-modulated (LN(x) (1 + scale) + shift) by a
conditioning vector made from the flow time tau, the behavior state z_r and the memory m_r.

What depends on (tau, chi) alone, each block's FiLM modulation and the context's keys and values,
is computed once by `FlowExpert.prepare` (`ExpertInputs`) and serves both stages' evaluations.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from policies.encoders import MaskedAttention, sinusoidal


@dataclass(frozen=True)
class BlockInputs:
    """One block's inputs besides the tokens.

    Attributes:
        scales, shifts: three (B, 1, d) FiLM modulations each, for the self-attention, the
            cross-attention and the MLP.
        context: the cross-attention's keys and values of Phi_r, each (B, heads, N, d / heads).
    """

    scales: tuple[torch.Tensor, ...]
    shifts: tuple[torch.Tensor, ...]
    context: tuple[torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class ExpertInputs:
    """What F_theta reads besides the stage tokens, for flow times tau and a condition chi.

    Attributes:
        blocks: one BlockInputs per block.
        context_mask: (B, N) bool, True on real context tokens.
    """

    blocks: tuple[BlockInputs, ...]
    context_mask: torch.Tensor


class ExpertBlock(nn.Module):
    """One FiLM-conditioned transformer block: tokens (B, Q, d) -> (B, Q, d)."""

    def __init__(self, d_model: int, n_heads: int):
        super().__init__()
        self.norms = nn.ModuleList(nn.LayerNorm(d_model, elementwise_affine=False) for _ in range(3))
        self.film = nn.Linear(d_model, 6 * d_model)
        self.self_attn = MaskedAttention(d_model, n_heads)
        self.cross_attn = MaskedAttention(d_model, n_heads)
        self.mlp = nn.Sequential(nn.Linear(d_model, 4 * d_model), nn.GELU(), nn.Linear(4 * d_model, d_model))

    def prepare(self, cond: torch.Tensor, context: torch.Tensor) -> BlockInputs:
        """The block's FiLM modulations of the conditioning vector cond (B, d) and its keys and
        values of the context (B, N, d)."""
        scale, shift = self.film(cond)[:, None, :].chunk(2, dim=-1)
        return BlockInputs(scale.chunk(3, dim=-1), shift.chunk(3, dim=-1), self.cross_attn.keys_values(context))

    def forward(self, x: torch.Tensor, inputs: BlockInputs, context_mask: torch.Tensor) -> torch.Tensor:
        film = lambda i: self.norms[i](x) * (1 + inputs.scales[i]) + inputs.shifts[i]  # noqa: E731
        h = film(0)
        x = x + self.self_attn(h, h)
        x = x + self.cross_attn.attend(film(1), inputs.context, context_mask)
        return x + self.mlp(film(2))


class FlowExpert(nn.Module):
    """F_theta(r, tau, Phi_r; z_r, m_r): stage tokens (B, H/2, d) -> outputs (B, H/2, 2 d_a).

    The output's first d_a features are the scaffold velocity (read under M_C), the last d_a the
    residual velocity (read under M_D).
    """

    def __init__(self, d_model: int, n_heads: int, layers: int, action_dim: int):
        super().__init__()
        self.d_model = d_model
        self.time = nn.Sequential(nn.Linear(d_model, d_model), nn.GELU(), nn.Linear(d_model, d_model))
        self.behavior = nn.Linear(2 * d_model, d_model)
        self.blocks = nn.ModuleList(ExpertBlock(d_model, n_heads) for _ in range(layers))
        self.head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, 2 * action_dim))

    def prepare(
        self, tau: torch.Tensor, context: torch.Tensor, context_mask: torch.Tensor, z: torch.Tensor, m: torch.Tensor
    ) -> ExpertInputs:
        """tau (B,), context (B, N, d) with mask (B, N), z and m (B, d) -> ExpertInputs."""
        cond = self.time(sinusoidal(1000.0 * tau, self.d_model)) + self.behavior(torch.cat([z, m], dim=-1))
        return ExpertInputs(tuple(block.prepare(cond, context) for block in self.blocks), context_mask)

    def forward(self, tokens: torch.Tensor, inputs: ExpertInputs) -> torch.Tensor:
        """tokens (B, Q, d) -> (B, Q, 2 d_a)."""
        x = tokens
        for block, block_inputs in zip(self.blocks, inputs.blocks):
            x = block(x, block_inputs, inputs.context_mask)
        return self.head(x)
