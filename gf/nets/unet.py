"""The ADM U-Net (Dhariwal & Nichol 2021) as a class-conditional velocity / noise network.

Time ``t`` in [0, 1] -> sinusoidal features (of ``1000 t``) -> 2-layer MLP; class label -> a learned
table with a null row (:class:`gf.nets.ClassEmbedding`); their sum conditions every residual block
through scale-shift GroupNorm (``h = norm(h) (1 + scale) + shift``). Residual blocks at each
resolution (``num_res_blocks`` per level, "depth" in the paper's ``tbl:imagenet_hp``), self-attention
at the given resolutions with ``num_head_channels`` per head, dropout in every block, zero-initialised
output convolutions.

Normalisation. ADM normalises with 32 groups, which at its widths (>= 128 channels) is >= 4 channels per
group. Here GroupNorm uses the largest group count <= 32 that divides the channels *and* leaves at least
``min_group_channels`` (4) channels per group: 28 groups for the paper's 196 channels, 32 for ADM's 192,
but 4 groups (not 16) for a 16-channel CPU net. A group of one channel is InstanceNorm: it removes every
channel's per-image mean, and after the output block's norm no channel carries the input's per-image mean
(its DC) any more. A flow barely notices, but an eps-prediction net must output ``eps ~ x_t`` at high noise,
DC included, and ``x1 = (x - sigma eps) / alpha`` amplifies the missing DC by ``1 / alpha_0 ~ 150``
(the grey/white DDPM digits of the first MNIST results; ``tests/test_unet.py`` checks that a per-channel
offset vanishes under one channel per group and survives under four).

A deviation from ADM needed for the paper's 196 channels (ADM and Meta's flow_matching use 192): attention
projects to ``heads x num_head_channels`` inner channels with ``heads = max(1, ch // num_head_channels)``
(identical to ADM whenever the channels are a multiple of the head width).
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gf.nets.base import VelocityNet
from gf.nets.embeddings import ClassEmbedding, IntervalEmbedding, SinusoidalTimeEmbedding, time_feature_scale

__all__ = ["ADMUNet", "ResBlock", "AttentionBlock", "norm_groups"]


def norm_groups(channels: int, max_groups: int = 32, min_group_channels: int = 4) -> int:
    """The largest group count ``g <= max_groups`` that divides ``channels`` with ``channels / g >=
    min_group_channels`` (1 group when the channels are fewer than ``min_group_channels``)."""
    top = max(1, min(max_groups, channels // max(1, min_group_channels)))
    return next(g for g in range(top, 0, -1) if channels % g == 0)


def normalization(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(norm_groups(channels), channels)


def zero_module(m: nn.Module) -> nn.Module:
    for p in m.parameters():
        nn.init.zeros_(p)
    return m


class ResBlock(nn.Module):
    """GroupNorm-SiLU-Conv, scale-shift by the embedding, GroupNorm-SiLU-Dropout-Conv (zero init), skip."""

    def __init__(self, in_ch: int, out_ch: int, emb_dim: int, dropout: float) -> None:
        super().__init__()
        self.in_layers = nn.Sequential(normalization(in_ch), nn.SiLU(), nn.Conv2d(in_ch, out_ch, 3, padding=1))
        self.emb = nn.Sequential(nn.SiLU(), nn.Linear(emb_dim, 2 * out_ch))
        self.out_norm = normalization(out_ch)
        self.out_layers = nn.Sequential(nn.SiLU(), nn.Dropout(dropout), zero_module(nn.Conv2d(out_ch, out_ch, 3, padding=1)))
        self.skip = nn.Identity() if in_ch == out_ch else nn.Conv2d(in_ch, out_ch, 1)

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h = self.in_layers(x)
        scale, shift = self.emb(emb)[:, :, None, None].chunk(2, dim=1)
        h = self.out_norm(h) * (1 + scale) + shift
        return self.skip(x) + self.out_layers(h)


class AttentionBlock(nn.Module):
    """Multi-head self-attention over the spatial positions, ``num_head_channels`` per head."""

    def __init__(self, channels: int, num_head_channels: int) -> None:
        super().__init__()
        self.heads = max(1, channels // num_head_channels)
        self.head_dim = num_head_channels
        inner = self.heads * self.head_dim
        self.norm = normalization(channels)
        self.qkv = nn.Conv1d(channels, 3 * inner, 1)
        self.proj = zero_module(nn.Conv1d(inner, channels, 1))

    def forward(self, x: Tensor, emb: Tensor | None = None) -> Tensor:
        b, c, h, w = x.shape
        qkv = self.qkv(self.norm(x).reshape(b, c, h * w))
        q, k, v = qkv.reshape(b, 3, self.heads, self.head_dim, h * w).transpose(-1, -2).unbind(1)
        out = F.scaled_dot_product_attention(q, k, v)  # (b, heads, hw, head_dim)
        out = out.transpose(-1, -2).reshape(b, self.heads * self.head_dim, h * w)
        return x + self.proj(out).reshape(b, c, h, w)


class Downsample(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, stride=2, padding=1)

    def forward(self, x: Tensor, emb: Tensor | None = None) -> Tensor:
        return self.conv(x)


class Upsample(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: Tensor, emb: Tensor | None = None) -> Tensor:
        return self.conv(F.interpolate(x, scale_factor=2, mode="nearest"))


class _Stage(nn.ModuleList):
    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        for layer in self:
            x = layer(x, emb)
        return x


class ADMUNet(VelocityNet):
    """ADM U-Net ``net(t, x, y, null_mask)`` for images ``(B, in_channels, image_size, image_size)``.

    Args:
        image_size: input resolution (square); must be divisible by ``2 ** (len(channel_mult) - 1)``.
        in_channels: image channels (output has the same).
        model_channels: base width (the paper: 196).
        num_res_blocks: residual blocks per resolution (the paper's "depth": 3).
        channel_mult: width multiplier per level (the paper: 1, 2, 3, 4).
        attention_resolutions: resolutions (in pixels) that get self-attention (the paper: 32, 16, 8).
        num_head_channels: channels per attention head (the paper: 64).
        dropout: dropout in residual blocks (the paper: 0.1).
        num_classes: number of class labels; ``None`` for an unconditional net.
    """

    condition = "class"  # gf.nets.base.condition_kind (no class embedding: "none")

    def __init__(
        self,
        image_size: int = 64,
        in_channels: int = 3,
        model_channels: int = 196,
        num_res_blocks: int = 3,
        channel_mult: Sequence[int] = (1, 2, 3, 4),
        attention_resolutions: Sequence[int] = (32, 16, 8),
        num_head_channels: int = 64,
        dropout: float = 0.1,
        num_classes: int | None = 1000,
        two_time: bool = False,
    ) -> None:
        super().__init__()
        levels = len(channel_mult)
        if image_size % (2 ** (levels - 1)):
            raise ValueError(f"image_size {image_size} is not divisible by 2**{levels - 1} (channel_mult {channel_mult})")
        self.image_size, self.in_channels = image_size, in_channels
        emb_dim = 4 * model_channels
        freq_dim = 2 * ((model_channels + 1) // 2)
        self.time_embed = nn.Sequential(
            SinusoidalTimeEmbedding(freq_dim, scale=time_feature_scale(two_time)), nn.Linear(freq_dim, emb_dim), nn.SiLU(),
            nn.Linear(emb_dim, emb_dim)
        )
        self.class_embed = ClassEmbedding(num_classes, emb_dim) if num_classes is not None else None
        if two_time:  # a two-time net u(x, t, r) (gf.nets.base)
            self.interval_emb = IntervalEmbedding(freq_dim, emb_dim)
        attn = set(int(r) for r in attention_resolutions)

        self.input_conv = nn.Conv2d(in_channels, model_channels, 3, padding=1)
        self.down = nn.ModuleList()
        skips, ch, res = [model_channels], model_channels, image_size
        for level, mult in enumerate(channel_mult):
            for _ in range(num_res_blocks):
                layers = [ResBlock(ch, mult * model_channels, emb_dim, dropout)]
                ch = mult * model_channels
                if res in attn:
                    layers.append(AttentionBlock(ch, num_head_channels))
                self.down.append(_Stage(layers))
                skips.append(ch)
            if level != levels - 1:
                self.down.append(_Stage([Downsample(ch)]))
                skips.append(ch)
                res //= 2
        self.middle = _Stage([ResBlock(ch, ch, emb_dim, dropout), AttentionBlock(ch, num_head_channels),
                              ResBlock(ch, ch, emb_dim, dropout)])
        self.up = nn.ModuleList()
        for level, mult in reversed(list(enumerate(channel_mult))):
            for i in range(num_res_blocks + 1):
                layers: list[nn.Module] = [ResBlock(ch + skips.pop(), mult * model_channels, emb_dim, dropout)]
                ch = mult * model_channels
                if res in attn:
                    layers.append(AttentionBlock(ch, num_head_channels))
                if level and i == num_res_blocks:
                    layers.append(Upsample(ch))
                    res *= 2
                self.up.append(_Stage(layers))
        self.out = nn.Sequential(normalization(ch), nn.SiLU(), zero_module(nn.Conv2d(ch, in_channels, 3, padding=1)))

    def forward(self, t: Tensor, x: Tensor, cond: Any = None, null_mask: Tensor | None = None,
                r: Tensor | None = None) -> Tensor:
        if x.ndim != 4 or x.shape[1] != self.in_channels or x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            raise ValueError(
                f"ADMUNet expects x of shape (B, {self.in_channels}, {self.image_size}, {self.image_size}), "
                f"got {tuple(x.shape)}"
            )
        emb = self.time_embed(self.batch_time(t, x))
        extra = self.interval_term(t, r, x)
        if extra is not None:
            emb = emb + extra
        if self.class_embed is not None:
            emb = emb + self.class_embed(cond, null_mask, batch=x.shape[0]).to(emb.dtype)
        h = self.input_conv(x)
        hs = [h]
        for stage in self.down:
            h = stage(h, emb)
            hs.append(h)
        h = self.middle(h, emb)
        for stage in self.up:
            h = stage(torch.cat([h, hs.pop()], dim=1), emb)
        return self.out(h)

