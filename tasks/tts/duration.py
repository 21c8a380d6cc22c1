"""Phone durations for TTS: Voicebox's regression duration model (Le et al. 2023, sec. 3.3), trained by infilling.

Durations are modelled in the log domain ``l = log(1 + frames)``. The model sees the phone sequence and the
durations of the *known* phones (``l * known`` plus the ``known`` flag) and predicts ``l`` for every phone::

    h    = Linear(cat[E(phone_ids), l * known, known])      (B, P, d)
    h    = h + GELU(Conv1d(h))                               convolutional positional embedding (padding zeroed)
    h    = VoiceboxTransformer(h, key_mask=phone_mask)       pre-norm layers with U-Net skips
    pred = Linear(h)                                         (B, P), zero at padding

Training (:meth:`DurationPredictor.loss`): per sample a contiguous span covering a fraction ``U[0.7, 1)`` of its
valid phones (rounded up) is masked, or all of them with probability 0.2; the loss is the L1 distance between the
predicted and the true ``log(1 + durations)`` over the masked phones (Voicebox's regression variant). Masking all
phones trains plain TTS; a partial span trains the infilling used with an audio prompt, whose phone durations
are known.

Inference (:meth:`DurationPredictor.predict`): ``frames = round(scale * (exp(pred) - 1))``, at least 1 on every
valid phone, 0 on padding; known durations are copied unchanged.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from gf.nets.voicebox import ConvPositionalEmbedding, VoiceboxTransformer

__all__ = ["DurationPredictor"]

_MAX_LOG_FRAMES = math.log1p(1e6)  # predictions are clamped below this (a million frames) before exp


class DurationPredictor(nn.Module):
    """Regression duration model ``(phone_ids, known log-durations) -> log(1 + frames)`` per phone.

    Args:
        num_phones: phone vocabulary size (ids ``0..num_phones-1``; 0 is PAD).
        d_model, num_layers, num_heads: the Transformer (Voicebox's duration model: 512, 8, 8).
        dropout: dropout in attention and feed-forward.
    """

    def __init__(self, num_phones: int = 128, d_model: int = 256, num_layers: int = 4, num_heads: int = 4,
                 dropout: float = 0.1) -> None:
        super().__init__()
        self.num_phones = num_phones
        self.phone_emb = nn.Embedding(num_phones, d_model)
        self.inp = nn.Linear(d_model + 2, d_model)
        self.conv_pos = ConvPositionalEmbedding(d_model, kernel_size=15, groups=math.gcd(16, d_model))
        self.transformer = VoiceboxTransformer(d_model, num_layers, num_heads, ff_mult=4, dropout=dropout)
        self.out = nn.Linear(d_model, 1)

    def _check(self, phone_ids: Tensor, phone_mask: Tensor, **others: Tensor | None) -> None:
        if phone_ids.ndim != 2:
            raise ValueError(f"DurationPredictor: phone_ids must have shape (B, P), got {tuple(phone_ids.shape)}")
        for name, value in (("phone_mask", phone_mask), *others.items()):
            if value is not None and value.shape != phone_ids.shape:
                raise ValueError(f"DurationPredictor: {name} must have phone_ids' shape {tuple(phone_ids.shape)}, "
                                 f"got {tuple(value.shape)}")
        ids = phone_ids[phone_mask.bool()]
        if ids.device.type == "cpu" and ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.num_phones):
            raise ValueError(f"DurationPredictor: phone ids must be in [0, {self.num_phones - 1}] (num_phones="
                             f"{self.num_phones}), got [{int(ids.min())}, {int(ids.max())}]")

    def forward(self, phone_ids: Tensor, context_logdur: Tensor, known: Tensor, phone_mask: Tensor) -> Tensor:
        """Predicted ``log(1 + frames)`` ``(B, P)``; ``context_logdur`` counts only where ``known``; 0 at padding."""
        self._check(phone_ids, phone_mask, context_logdur=context_logdur, known=known)
        mask = phone_mask.bool()
        known = known.bool() & mask
        ids = torch.where(mask, phone_ids.long(), torch.zeros_like(phone_ids, dtype=torch.long))
        emb = self.phone_emb(ids)
        ctx = torch.where(known, context_logdur.to(emb.dtype), torch.zeros((), dtype=emb.dtype, device=emb.device))
        h = self.inp(torch.cat([emb, ctx[..., None], known[..., None].to(emb.dtype)], dim=-1))
        h = self.transformer(self.conv_pos(h, mask), mask)
        pred = self.out(h).squeeze(-1)
        return torch.where(mask, pred, torch.zeros((), dtype=pred.dtype, device=pred.device))

    @staticmethod
    def span_mask(phone_mask: Tensor, generator: torch.Generator | None = None, p_all: float = 0.2,
                  min_frac: float = 0.7) -> Tensor:
        """The phones to infill ``(B, P)`` bool: per sample a contiguous span of ``ceil(f n)`` of its ``n`` valid
        phones, ``f ~ U[min_frac, 1)`` at a uniform start, or all ``n`` with probability ``p_all``.

        Valid phones are assumed to be a prefix (right padding), as the collate produces.
        """
        mask = phone_mask.bool()
        b, p = mask.shape
        dev = generator.device if generator is not None else mask.device
        u = torch.rand(b, 3, generator=generator, device=dev).to(mask.device)
        n = mask.sum(dim=1)
        length = torch.ceil((min_frac + (1.0 - min_frac) * u[:, 0]) * n).long().clamp(max=n)
        length = torch.where(u[:, 2] < p_all, n, length)
        start = torch.floor(u[:, 1] * (n - length + 1)).long().clamp(min=0)
        start = torch.minimum(start, n - length)
        pos = torch.arange(p, device=mask.device)[None, :]
        return (pos >= start[:, None]) & (pos < (start + length)[:, None]) & mask

    def loss(self, phone_ids: Tensor, durations: Tensor, phone_mask: Tensor,
             generator: torch.Generator | None = None) -> Tensor:
        """L1 on ``log(1 + durations)`` over a masked span (:meth:`span_mask`), the rest given as context."""
        self._check(phone_ids, phone_mask, durations=durations)
        mask = phone_mask.bool()
        target = torch.log1p(durations.clamp(min=0).to(self.out.weight.dtype))
        masked = self.span_mask(mask, generator)
        pred = self(phone_ids, target, mask & ~masked, mask)
        count = masked.sum()
        err = torch.where(masked, (pred - target).abs(), torch.zeros((), dtype=pred.dtype, device=pred.device))
        return err.sum() / count.clamp(min=1)

    @torch.no_grad()
    def predict(self, phone_ids: Tensor, phone_mask: Tensor, known_durations: Tensor | None = None,
                known: Tensor | None = None, scale: float = 1.0) -> Tensor:
        """Durations in frames ``(B, P)`` long: ``round(scale * (exp(pred) - 1))`` clamped to >= 1 on valid phones,
        0 on padding, and ``known_durations`` copied where ``known`` (both or neither must be given).

        Runs in eval mode (no dropout) and restores the previous mode.
        """
        if (known_durations is None) != (known is None):
            raise ValueError("DurationPredictor.predict: pass known_durations and known together (or neither)")
        if scale <= 0:
            raise ValueError(f"DurationPredictor.predict: scale must be > 0, got {scale}")
        self._check(phone_ids, phone_mask, known_durations=known_durations, known=known)
        mask = phone_mask.bool()
        if known is None:
            known = torch.zeros_like(mask)
            known_durations = torch.zeros_like(phone_ids, dtype=torch.long)
        known = known.bool() & mask
        known_durations = known_durations.long()
        context = torch.log1p(known_durations.clamp(min=0).to(self.out.weight.dtype))
        was_training = self.training
        self.eval()
        try:
            pred = self(phone_ids, context, known, mask)
        finally:
            self.train(was_training)
        frames = torch.round(scale * torch.expm1(pred.float().clamp(0.0, _MAX_LOG_FRAMES))).long().clamp(min=1)
        frames = torch.where(known, known_durations, frames)
        return torch.where(mask, frames, torch.zeros_like(frames))
