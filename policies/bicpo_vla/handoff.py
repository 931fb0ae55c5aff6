"""The handoff projector P_psi (eq:handoff)."""

from __future__ import annotations

import torch
from torch import nn


class HandoffProjector(nn.Module):
    """g_k = P_psi([LN(h_{r+k}); LN(dh)]) (eq:handoff).

    Input: the rolled handoff features (B, 6n) = [h_{r+k}; dh], each half h = [q; v; a] of 3n
    (what `bicpo_wbc.runtime.rollout.HandoffBatch.features` returns). Output g_k (B, d). The
    halves are normalized separately so that the small displacement dh is not drowned by the
    absolute state.
    """

    def __init__(self, n_channels: int, d_model: int):
        super().__init__()
        self.half = 3 * n_channels
        self.norm_state = nn.LayerNorm(self.half)
        self.norm_delta = nn.LayerNorm(self.half)
        self.mlp = nn.Sequential(nn.Linear(2 * self.half, d_model), nn.GELU(), nn.Linear(d_model, d_model))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        state, delta = features.split(self.half, dim=-1)
        return self.mlp(torch.cat([self.norm_state(state), self.norm_delta(delta)], dim=-1))  # eq:handoff
