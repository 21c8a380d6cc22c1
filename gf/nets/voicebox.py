"""The Voicebox network (Le et al. 2023, "Voicebox: Text-Guided Multilingual Universal Speech Generation at Scale").

Voicebox's audio model is a flow-matching velocity field ``u(t, x | phones, context)`` on log-mel frames: given
the noisy mel ``x`` (``B, T, M``), the frame-aligned phone sequence and a masked audio context (the known mel
frames, zeros where audio is to be generated), it predicts the velocity at every frame (text-to-speech and
infilling are the same task with different context masks). :class:`VoiceboxNet` computes::

    h   = Linear(cat[x, context, E_phone(phones)])                    (B, T, d)   E_phone has a learned null row
    h   = h + GELU(Conv1d_{k, groups}(h))                             convolutional positional embedding
    h   = cat[MLP(sinusoidal(t)), h]                                  (B, 1 + T, d) the time token in front
    for i < L//2:          h = Layer_i(h);  skip_i = h                U-Net-style skips between the halves
    for j >= L - L//2:     h = Layer_j(Linear(cat[h, skip_{L-1-j}]))  (the middle layer of an odd L has none)
    out = Linear(LayerNorm(h[:, 1:]))                                 (B, T, M), zero at padded frames

Layers are pre-norm Transformer encoder layers (multi-head self-attention, GELU feed-forward of width
``ff_mult * d``) with a key padding mask, so padded frames are never attended to. Padding is zeroed before the
convolution, so a sample's output does not depend on how much padding the batch adds (``Conv1d`` pads with zeros
too). Voicebox additionally biases attention with a symmetric ALiBi term; here position comes from the
convolutional embedding alone.

Classifier-free guidance: ``null_mask`` (``B,``) replaces a sample's phones by the learned null phone embedding
**and** its context by zeros (text and audio context are dropped together, as in Voicebox); ``frame_mask`` is
never dropped. ``cond=None`` is the null condition for the whole batch with every frame valid; for a padded
batch pass the condition dict with ``null_mask`` all true instead.

Voicebox's full size (:data:`VOICEBOX_FULL_SIZE`, :meth:`VoiceboxNet.voicebox_full`) is 24 layers, 16 heads,
``d_model`` 1024, feed-forward 4096: 332.5M parameters here, the paper's ~330M (``tests/test_voicebox_net.py``
counts them on the meta device). The default (``d_model`` 256, 8 layers, 4 heads, 100 mels, 128 phones) has 7.23M.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gf.nets.base import VelocityNet
from gf.nets.embeddings import IntervalEmbedding, SinusoidalTimeEmbedding, _null_rows, time_feature_scale

__all__ = ["VoiceboxNet", "VoiceboxTransformer", "TransformerLayer", "ConvPositionalEmbedding", "VOICEBOX_FULL_SIZE"]

#: Voicebox's audio model (Le et al. 2023, sec. 5.1): 24 layers, 16 heads, 1024 dims, 4096 feed-forward, ~330M params.
VOICEBOX_FULL_SIZE: dict[str, int] = {"d_model": 1024, "num_layers": 24, "num_heads": 16, "ff_mult": 4}

_COND_KEYS = ("phones", "context", "frame_mask")


class ConvPositionalEmbedding(nn.Module):
    """``h + GELU(Conv1d(h))`` along time on ``(B, T, d)``, with padded frames zeroed before and after the conv.

    Zeroing padding first makes the output on valid frames independent of the padding length (the convolution's
    own padding is zeros too). An even ``kernel_size`` drops the last output frame to keep ``T`` frames.
    """

    def __init__(self, dim: int, kernel_size: int = 31, groups: int = 16) -> None:
        super().__init__()
        if kernel_size < 1:
            raise ValueError(f"ConvPositionalEmbedding: kernel_size must be >= 1, got {kernel_size}")
        if dim % groups:
            raise ValueError(f"ConvPositionalEmbedding: d_model {dim} is not divisible into conv_pos_groups={groups} groups")
        self.conv = nn.Conv1d(dim, dim, kernel_size, padding=kernel_size // 2, groups=groups)

    def forward(self, h: Tensor, mask: Tensor | None = None) -> Tensor:
        if mask is not None:
            h = torch.where(mask[..., None], h, torch.zeros((), dtype=h.dtype, device=h.device))
        pos = self.conv(h.transpose(1, 2))[..., : h.shape[1]].transpose(1, 2)
        h = h + F.gelu(pos)
        if mask is not None:
            h = torch.where(mask[..., None], h, torch.zeros((), dtype=h.dtype, device=h.device))
        return h


class TransformerLayer(nn.Module):
    """Pre-norm Transformer encoder layer: ``h + MHA(LN(h))`` then ``h + FFN(LN(h))`` (GELU, width ``ff_mult d``).

    ``attn_mask`` is a bool ``(B, 1, 1, S)`` key mask (``True``: attend), passed to ``scaled_dot_product_attention``.
    """

    def __init__(self, dim: int, num_heads: int, ff_mult: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"TransformerLayer: d_model {dim} is not divisible by num_heads={num_heads}")
        self.num_heads, self.dropout = num_heads, dropout
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_mult * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff_mult * dim, dim))
        self.drop = nn.Dropout(dropout)

    def forward(self, h: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        b, s, d = h.shape
        q, k, v = self.qkv(self.norm1(h)).view(b, s, 3, self.num_heads, d // self.num_heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0)
        h = h + self.drop(self.proj(a.transpose(1, 2).reshape(b, s, d)))
        return h + self.drop(self.ff(self.norm2(h)))


class VoiceboxTransformer(nn.Module):
    """``num_layers`` :class:`TransformerLayer` with Voicebox's U-Net skips, then a final LayerNorm.

    The outputs of layers ``i < L//2`` are stored; layer ``j >= L - L//2`` takes ``Linear(cat[h, skip_{L-1-j}])``
    (for even ``L`` that is the spec's ``j >= L/2``). ``key_mask`` ``(B, S)`` marks the positions that may be
    attended to; a row with no valid position attends to all (its outputs are meaningless and left to the caller).
    """

    def __init__(self, dim: int, num_layers: int, num_heads: int, ff_mult: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"VoiceboxTransformer: num_layers must be >= 1, got {num_layers}")
        self.num_layers, self.half = num_layers, num_layers // 2
        self.layers = nn.ModuleList([TransformerLayer(dim, num_heads, ff_mult, dropout) for _ in range(num_layers)])
        self.skips = nn.ModuleList([nn.Linear(2 * dim, dim) for _ in range(self.half)])
        self.norm = nn.LayerNorm(dim)

    def forward(self, h: Tensor, key_mask: Tensor | None = None) -> Tensor:
        attn_mask = None
        if key_mask is not None:
            key_mask = key_mask | ~key_mask.any(dim=1, keepdim=True)
            attn_mask = key_mask[:, None, None, :]
        stored: list[Tensor] = []
        first_up = self.num_layers - self.half
        for i, layer in enumerate(self.layers):
            if i >= first_up:
                h = self.skips[i - first_up](torch.cat([h, stored[self.num_layers - 1 - i]], dim=-1))
            h = layer(h, attn_mask)
            if i < self.half:
                stored.append(h)
        return self.norm(h)


class VoiceboxNet(VelocityNet):
    """Voicebox's audio model ``net(t, x, cond, null_mask)`` on log-mel frames ``x`` of shape ``(B, T, n_mels)``.

    ``cond`` is ``None`` (null condition, all frames valid) or a dict with
    ``"phones"`` (``B, T`` long, frame-aligned ids in ``[0, num_phones)``, required),
    ``"context"`` (``B, T, n_mels`` masked mel context, zeros where unknown; optional, default zeros) and
    ``"frame_mask"`` (``B, T`` bool, ``True`` on valid frames; optional, default all valid).
    The output has ``x``'s shape and is zero at padded frames.

    Args:
        n_mels: mel bins ``M``.
        num_phones: phone vocabulary size (ids ``0..num_phones-1``; row ``num_phones`` is the learned null).
        d_model, num_layers, num_heads, ff_mult: Transformer width, depth, heads, feed-forward multiplier.
        phone_dim: phone embedding width (default ``d_model // 2``).
        dropout: dropout in attention and feed-forward.
        conv_pos_kernel, conv_pos_groups: the convolutional positional embedding (Voicebox: 31, 16).
    """

    condition = "dict"  # gf.nets.base.condition_kind

    def __init__(
        self,
        n_mels: int = 100,
        num_phones: int = 128,
        d_model: int = 256,
        num_layers: int = 8,
        num_heads: int = 4,
        ff_mult: int = 4,
        phone_dim: int | None = None,
        dropout: float = 0.0,
        conv_pos_kernel: int = 31,
        conv_pos_groups: int = 16,
        two_time: bool = False,
    ) -> None:
        super().__init__()
        if d_model % 2:
            raise ValueError(f"VoiceboxNet: d_model must be even (sinusoidal time features), got {d_model}")
        if num_phones < 1:
            raise ValueError(f"VoiceboxNet: num_phones must be >= 1, got {num_phones}")
        phone_dim = d_model // 2 if phone_dim is None else phone_dim
        self.n_mels, self.num_phones, self.d_model = n_mels, num_phones, d_model
        self.phone_emb = nn.Embedding(num_phones + 1, phone_dim)  # row num_phones: the learned null phone
        self.inp = nn.Linear(2 * n_mels + phone_dim, d_model)
        self.conv_pos = ConvPositionalEmbedding(d_model, conv_pos_kernel, conv_pos_groups)
        self.time_emb = nn.Sequential(SinusoidalTimeEmbedding(d_model, scale=time_feature_scale(two_time)),
                                      nn.Linear(d_model, d_model), nn.SiLU(),
                                      nn.Linear(d_model, d_model))
        if two_time:  # a two-time net u(x, t, r) (gf.nets.base)
            self.interval_emb = IntervalEmbedding(d_model, d_model)
        self.transformer = VoiceboxTransformer(d_model, num_layers, num_heads, ff_mult, dropout)
        self.out = nn.Linear(d_model, n_mels)

    @classmethod
    def voicebox_full(cls, **overrides: Any) -> "VoiceboxNet":
        """Voicebox's full-size audio model (:data:`VOICEBOX_FULL_SIZE`, ~330M parameters); ``overrides`` win."""
        return cls(**{**VOICEBOX_FULL_SIZE, **overrides})

    def _condition(self, cond: Any, x: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        """Validated ``(phones, context, frame_mask)`` of a condition dict (``None`` entries when absent)."""
        if not isinstance(cond, dict):
            raise ValueError(f"VoiceboxNet: cond must be None or a dict with keys {_COND_KEYS}, got {type(cond).__name__}")
        unknown = sorted(set(cond) - set(_COND_KEYS))
        if unknown:
            raise ValueError(f"VoiceboxNet: unknown cond key(s) {unknown}; expected {list(_COND_KEYS)}")
        if "phones" not in cond:
            raise ValueError("VoiceboxNet: cond needs 'phones' (B, T) long frame-aligned phone ids")
        b, t = x.shape[:2]
        phones, context, frame_mask = cond["phones"], cond.get("context"), cond.get("frame_mask")
        if phones.shape != (b, t):
            raise ValueError(f"VoiceboxNet: cond['phones'] must have shape ({b}, {t}), got {tuple(phones.shape)}")
        if context is not None and context.shape != x.shape:
            raise ValueError(f"VoiceboxNet: cond['context'] must have x's shape {tuple(x.shape)}, got {tuple(context.shape)}")
        if frame_mask is not None:
            if frame_mask.shape != (b, t):
                raise ValueError(f"VoiceboxNet: cond['frame_mask'] must have shape ({b}, {t}), got {tuple(frame_mask.shape)}")
            frame_mask = frame_mask.to(device=x.device, dtype=torch.bool)
        phones = phones.to(x.device).long()
        if frame_mask is not None:
            phones = torch.where(frame_mask, phones, torch.zeros_like(phones))  # ids at padding do not matter
        # checked on CPU only (on an accelerator the check would sync every forward)
        if phones.device.type == "cpu" and phones.numel() and (int(phones.min()) < 0 or int(phones.max()) >= self.num_phones):
            raise ValueError(f"VoiceboxNet: cond['phones'] ids must be in [0, {self.num_phones - 1}] (num_phones="
                             f"{self.num_phones}), got [{int(phones.min())}, {int(phones.max())}]")
        return phones, context, frame_mask

    def forward(self, t: Tensor, x: Tensor, cond: Any = None, null_mask: Tensor | None = None,
                r: Tensor | None = None) -> Tensor:
        if x.ndim != 3 or x.shape[2] != self.n_mels:
            raise ValueError(f"VoiceboxNet expects x of shape (B, T, {self.n_mels}), got {tuple(x.shape)}")
        b, n = x.shape[:2]
        t = self.batch_time(t, x)
        if t.shape != (b,):
            if t.numel() != 1:
                raise ValueError(f"VoiceboxNet: t must be a scalar or have shape ({b},), got {tuple(t.shape)}")
            t = t.reshape(()).expand(b)
        phones = context = frame_mask = None
        if cond is not None:
            phones, context, frame_mask = self._condition(cond, x)
        null = _null_rows(null_mask, cond is None, b, x.device)
        null_id = torch.full((), self.num_phones, dtype=torch.long, device=x.device)
        phones = null_id.expand(b, n) if phones is None else torch.where(null[:, None], null_id, phones)
        zero = torch.zeros((), dtype=x.dtype, device=x.device)
        context = zero.expand_as(x) if context is None else torch.where(null[:, None, None], zero, context.to(x.dtype))
        if frame_mask is not None:  # padded frames may hold anything (even NaN): zero them before any arithmetic
            x = torch.where(frame_mask[..., None], x, zero)
            context = torch.where(frame_mask[..., None], context, zero)

        h = self.inp(torch.cat([x, context, self.phone_emb(phones).to(x.dtype)], dim=-1))
        h = self.conv_pos(h, frame_mask)
        temb = self.time_emb(t)
        extra = self.interval_term(t, r, x)
        if extra is not None:
            temb = temb + extra
        h = torch.cat([temb.to(h.dtype)[:, None, :], h], dim=1)
        key_mask = None
        if frame_mask is not None:
            key_mask = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=x.device), frame_mask], dim=1)
        out = self.out(self.transformer(h, key_mask)[:, 1:])
        if frame_mask is not None:
            out = torch.where(frame_mask[..., None], out, torch.zeros((), dtype=out.dtype, device=out.device))
        return out

