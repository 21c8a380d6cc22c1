"""The temporal U-Net of Diffuser (Janner et al. 2022) / Decision Diffuser (Ajay et al. 2022) for state sequences.

Input ``x`` is a sequence ``(B, H, D)`` (H time steps of D-dimensional states; the paper's RL setting is
``H = 64``, ``D = 11`` for hopper). Internally the sequence is ``(B, D, H)``: 1-D convolutions run along time.

* Residual blocks (``sec:rl_experiments``, ``app:expr_details``): two 1-D convolutions (kernel 5), each followed
  by GroupNorm (8 groups) and Mish; the embedding is added after the first one; a 1x1 convolution on the skip
  when the width changes.
* ``dim_mults`` levels: two residual blocks per level, then a stride-2 convolution (not after the last level);
  two middle blocks; the decoder mirrors the encoder with skip connections and transposed convolutions; a last
  convolution block and a 1x1 convolution back to ``D`` channels. ``H`` must be divisible by
  ``2 ** (len(dim_mults) - 1)``.
* Time ``t`` in [0, 1] -> sinusoidal features (of ``1000 t``) -> 2-layer MLP (``dim -> 4 dim -> dim``, Mish).
* The condition (the scaled return-to-go, ``(B, cond_dim)``) -> 3-layer MLP (``cond_dim -> dim -> 4 dim -> dim``,
  Mish), replaced by a **learned** null embedding where ``null_mask`` is true (Decision Diffuser multiplies the
  embedding by a 0/1 mask, i.e. a fixed zero null token). Time and condition embeddings are concatenated.

Decision Diffuser's size is ``dim=128, dim_mults=(1, 4, 8)``: 59.7M parameters at ``D = 11``
(``tests/test_temporal_unet.py`` checks the count). On 2 CPU cores ``dim=32, dim_mults=(1, 2, 4)`` (about 1M
parameters) is the size that trains in minutes.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import Tensor, nn

from gf.nets.base import VelocityNet
from gf.nets.embeddings import IntervalEmbedding, SinusoidalTimeEmbedding, _null_rows, time_feature_scale

__all__ = ["TemporalUNet", "ResidualTemporalBlock", "Conv1dBlock", "ReturnEmbedding"]


class Conv1dBlock(nn.Sequential):
    """``Conv1d(kernel, same padding) -> GroupNorm(n_groups) -> Mish`` on ``(B, C, H)``."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 5, n_groups: int = 8) -> None:
        if out_ch % n_groups:
            raise ValueError(f"Conv1dBlock: {out_ch} channels are not divisible into {n_groups} groups")
        super().__init__(nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
                         nn.GroupNorm(n_groups, out_ch), nn.Mish())


class ResidualTemporalBlock(nn.Module):
    """``out = block2(block1(x) + W emb) + skip(x)``: two :class:`Conv1dBlock` with the embedding added between."""

    def __init__(self, in_ch: int, out_ch: int, emb_dim: int, kernel_size: int = 5) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(in_ch, out_ch, kernel_size)
        self.block2 = Conv1dBlock(out_ch, out_ch, kernel_size)
        self.emb = nn.Sequential(nn.Mish(), nn.Linear(emb_dim, out_ch))
        self.skip = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h = self.block1(x) + self.emb(emb)[:, :, None]
        return self.block2(h) + self.skip(x)


class ReturnEmbedding(nn.Module):
    """``cond (B, cond_dim) -> Linear, Mish, Linear, Mish, Linear -> (B, dim)`` with a learned null embedding."""

    def __init__(self, cond_dim: int, dim: int) -> None:
        super().__init__()
        self.cond_dim = cond_dim
        self.mlp = nn.Sequential(nn.Linear(cond_dim, dim), nn.Mish(), nn.Linear(dim, 4 * dim), nn.Mish(),
                                 nn.Linear(4 * dim, dim))
        self.null = nn.Parameter(torch.zeros(dim))

    def forward(self, cond: Tensor | None, null_mask: Tensor | None, batch: int) -> Tensor:
        if cond is None:
            return self.null.expand(batch, -1)
        cond = cond.reshape(cond.shape[0], -1).to(self.null.dtype)
        if cond.shape[1] != self.cond_dim:
            raise ValueError(f"the condition must have {self.cond_dim} features (the return), got {cond.shape[1]}")
        null = _null_rows(null_mask, False, batch, cond.device)
        return torch.where(null[:, None], self.null.expand(batch, -1), self.mlp(cond))


class TemporalUNet(VelocityNet):
    """Temporal U-Net ``net(t, x, cond, null_mask)`` on state sequences ``x`` of shape ``(B, horizon, transition_dim)``.

    Args:
        transition_dim: the per-step feature size ``D`` (the state dimension for Decision Diffuser's planner).
        horizon: the sequence length ``H`` (checked against the input; divisible by ``2**(len(dim_mults)-1)``).
        dim: the base width (channels at the first level, and the embedding width).
        dim_mults: channel multipliers per level.
        cond_dim: features of the condition (1: the return-to-go); ``None`` for an unconditional net.
        kernel_size: the temporal convolution width (5 in Diffuser).
    """

    condition = "vector"  # gf.nets.base.condition_kind

    def __init__(
        self,
        transition_dim: int,
        horizon: int = 64,
        dim: int = 128,
        dim_mults: Sequence[int] = (1, 4, 8),
        cond_dim: int | None = 1,
        kernel_size: int = 5,
        two_time: bool = False,
    ) -> None:
        super().__init__()
        dim_mults = tuple(int(m) for m in dim_mults)
        if not dim_mults:
            raise ValueError("TemporalUNet: dim_mults needs at least one level")
        factor = 2 ** (len(dim_mults) - 1)
        if horizon % factor:
            raise ValueError(f"TemporalUNet: horizon {horizon} must be divisible by 2**(len(dim_mults)-1) = {factor}")
        self.transition_dim, self.horizon = transition_dim, horizon
        dims = [transition_dim, *(dim * m for m in dim_mults)]
        in_out = list(zip(dims[:-1], dims[1:]))
        self.time_emb = nn.Sequential(SinusoidalTimeEmbedding(dim, scale=time_feature_scale(two_time)),
                                      nn.Linear(dim, 4 * dim), nn.Mish(),
                                      nn.Linear(4 * dim, dim))
        if two_time:  # a two-time net u(x, t, r) (gf.nets.base)
            self.interval_emb = IntervalEmbedding(dim, dim, 4 * dim, nn.Mish)
        self.cond_emb = ReturnEmbedding(cond_dim, dim) if cond_dim is not None else None
        emb_dim = 2 * dim if cond_dim is not None else dim
        last = len(in_out) - 1
        self.downs = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(in_out):
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(d_in, d_out, emb_dim, kernel_size),
                ResidualTemporalBlock(d_out, d_out, emb_dim, kernel_size),
                nn.Conv1d(d_out, d_out, 3, 2, 1) if i < last else nn.Identity(),
            ]))
        mid = dims[-1]
        self.mid = nn.ModuleList([ResidualTemporalBlock(mid, mid, emb_dim, kernel_size),
                                  ResidualTemporalBlock(mid, mid, emb_dim, kernel_size)])
        self.ups = nn.ModuleList()
        for d_in, d_out in reversed(in_out[1:]):
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(2 * d_out, d_in, emb_dim, kernel_size),
                ResidualTemporalBlock(d_in, d_in, emb_dim, kernel_size),
                nn.ConvTranspose1d(d_in, d_in, 4, 2, 1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(dim, dim, kernel_size), nn.Conv1d(dim, transition_dim, 1))

    def forward(self, t: Tensor, x: Tensor, cond: Any = None, null_mask: Tensor | None = None,
                r: Tensor | None = None) -> Tensor:
        if x.ndim != 3 or x.shape[1] != self.horizon or x.shape[2] != self.transition_dim:
            raise ValueError(f"TemporalUNet expects x of shape (B, {self.horizon}, {self.transition_dim}), "
                             f"got {tuple(x.shape)}")
        b = x.shape[0]
        emb = self.time_emb(self.batch_time(t, x))
        extra = self.interval_term(t, r, x)
        if extra is not None:
            emb = emb + extra
        if self.cond_emb is not None:
            emb = torch.cat([emb, self.cond_emb(cond, null_mask, b)], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for block1, block2, down in self.downs:
            h = block2(block1(h, emb), emb)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, emb)
        for block1, block2, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(block2(block1(h, emb), emb))
        return self.final(h).transpose(1, 2)
