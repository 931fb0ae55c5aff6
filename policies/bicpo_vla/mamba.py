"""A causal Mamba block with a sequential selective scan in plain PyTorch (Gu and Dao, 2023).

The scan loops over time, which is cheap for the short histories here (T <= 16). Padded steps
(mask False) leave the recurrent state untouched and feed zeros to the causal convolution, so a
left-padded history gives the same outputs on its real steps as the unpadded one.

The scan is one autograd function (`selective_scan`) with its backward written out as the
reverse-time recurrence: autograd through the loop would record, and walk back, a dozen
(B, d_inner, N) tensors per step.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class _SelectiveScan(torch.autograd.Function):
    """y_t = h_t c_t with h_t = exp(dt_t a) h_{t-1} + (dt_t x_t) b_t^T, h_{-1} = 0.

    Shapes: x, dt (B, T, D); b, c (B, T, N); a (D, N); y (B, T, D). The states h (B, T, D, N)
    and the decays exp(dt_t a) are kept for the backward pass.
    """

    @staticmethod
    def forward(ctx, x, dt, b, c, a):
        decay = torch.exp(dt[..., None] * a)  # (B, T, D, N)
        h = (dt * x)[..., None] * b[:, :, None, :]  # the drive (dt_t x_t) b_t^T, then the states
        for t in range(1, x.shape[1]):
            h[:, t].addcmul_(decay[:, t], h[:, t - 1])
        ctx.save_for_backward(x, dt, b, c, a, decay, h)
        return (h * c[:, :, None, :]).sum(-1)

    @staticmethod
    def backward(ctx, gy):
        x, dt, b, c, a, decay, h = ctx.saved_tensors
        g = gy[..., None] * c[:, :, None, :]  # d loss / d h_t: its own output, then what h_{t+1} passes back
        for t in range(x.shape[1] - 2, -1, -1):
            g[:, t].addcmul_(decay[:, t + 1], g[:, t + 1])
        gu = (g * b[:, :, None, :]).sum(-1)  # d loss / d (dt_t x_t)
        gb = (g * (dt * x)[..., None]).sum(-2)
        gc = (h * gy[..., None]).sum(-2)
        g_log = g[:, 1:] * h[:, :-1] * decay[:, 1:]  # d loss / d (dt_t a), t >= 1 (h_{-1} = 0)
        gdt = gu * x
        gdt[:, 1:] += (g_log * a).sum(-1)
        ga = (g_log * dt[:, 1:, :, None]).sum((0, 1))
        return gu * dt, gdt, gb, gc, ga


def selective_scan(x: torch.Tensor, dt: torch.Tensor, b: torch.Tensor, c: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """The selective scan y (B, T, D) of inputs x (B, T, D) with step sizes dt (B, T, D), input
    and output projections b, c (B, T, N) and state matrix a (D, N) (diagonal per channel):
    h_t = exp(dt_t a) h_{t-1} + dt_t x_t b_t, y_t = h_t c_t, from h = 0."""
    return _SelectiveScan.apply(x, dt, b, c, a)


class MambaBlock(nn.Module):
    """Pre-norm residual Mamba block: (B, T, d) -> (B, T, d).

    Args:
        d_model: token width d.
        d_state: state size N per inner channel.
        expand: inner width d_inner = expand * d.
        d_conv: causal depthwise convolution width.
    """

    def __init__(self, d_model: int, d_state: int = 16, expand: int = 2, d_conv: int = 4):
        super().__init__()
        d_inner = expand * d_model
        self.dt_rank = math.ceil(d_model / 16)
        self.d_state = d_state
        self.norm = nn.LayerNorm(d_model)
        self.in_proj = nn.Linear(d_model, 2 * d_inner)
        self.conv = nn.Conv1d(d_inner, d_inner, d_conv, groups=d_inner, padding=d_conv - 1)
        self.x_proj = nn.Linear(d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, d_inner)
        # S4D-real initialization: A = -(1, 2, ..., N) per channel.
        self.A_log = nn.Parameter(torch.log(torch.arange(1, d_state + 1, dtype=torch.float32)).repeat(d_inner, 1))
        self.D = nn.Parameter(torch.ones(d_inner))
        self.out_proj = nn.Linear(d_inner, d_model)

    def _causal_conv(self, x: torch.Tensor) -> torch.Tensor:
        """The causal depthwise convolution of x (B, T, d_inner): y_t = bias + sum_j w_j x_{t-K+1+j},
        zeros before the first step; `self.conv`'s weights, written as K shifted products (cheaper
        than the convolution kernel for a few steps)."""
        steps, width = x.shape[1], self.conv.kernel_size[0]
        padded = F.pad(x, (0, 0, width - 1, 0))  # (B, T + K - 1, d_inner)
        weight = self.conv.weight[:, 0, :]  # (d_inner, K)
        y = self.conv.bias + padded[:, :steps] * weight[:, 0]
        for j in range(1, width):
            y = torch.addcmul(y, padded[:, j : j + steps], weight[:, j])
        return y

    def forward(self, u: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """u (B, T, d), mask (B, T) bool (True on real steps) -> (B, T, d)."""
        keep = mask.unsqueeze(-1).to(u.dtype)
        x, gate = self.in_proj(self.norm(u)).chunk(2, dim=-1)
        x = F.silu(self._causal_conv(x * keep))
        dt, b, c = self.x_proj(x).split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = F.softplus(self.dt_proj(dt)) * keep  # dt = 0 on padding: the state carries over unchanged
        a = -torch.exp(self.A_log)  # (d_inner, N)
        y = (selective_scan(x, dt, b.contiguous(), c.contiguous(), a) + self.D * x) * F.silu(gate)
        return u + self.out_proj(y)
