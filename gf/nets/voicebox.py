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

**Conditioning options** (all off by default; off, the net has the parameters, ``state_dict`` keys, outputs and
recorded ``init_args`` it had before they existed). With any of them on, the third block of the input projection
is the per-frame text feature ``e_f`` below instead of ``E_phone(phones_f)``, and the condition needs the phone
sequence ``phone_ids`` (``B, P``) and its frame ``durations`` (``B, P``, zeros at padding, summing to each
sample's valid frames; frame ``f`` lies in phone ``p(f) = #{q : D_q <= f}``, ``D = cumsum(durations)``)::

    text_encoder_layers = N > 0:  s = ConvNeXt_N(E_phone(phone_ids))          (B, P, phone_dim), masked at padding
                                  e_f = s[p(f)]                               spread over frames with the durations
                      otherwise:  e_f = E_phone(phones_f)
    phone_position:               e_f = cat[e_f, (k + 0.5) / d, log(1 + d)]  frame k of its phone of d frames
    prior:                        mu_f = MLP(e_f)                             (B, T, M), net.prior_mel(cond)
    h = Linear(cat[x, context, e, mu])                                        (mu only with prior)

A ConvNeXt block (F5-TTS's text embedding) is ``s + Linear(GELU(Linear_{ff_mult d}(LN(DWConv_k(s)))))`` with the
padded phones zeroed before each depthwise convolution, so a sample's features do not depend on the batch's
padding. ConvNeXt-V2's global response normalization (which F5-TTS uses) is left out: it normalizes by a norm
over the whole sequence, so every phone's features would depend on the utterance's length and content
everywhere; here each phone sees ``N (k - 1)`` neighbours and the Transformer does the global mixing. The prior
is Grad-TTS's / Matcha-TTS's text-predicted mel mean; the module trains it by regression on the mel
(:class:`tasks.tts.module.TTSFlowModule` ``prior_weight``) and may use it as the flow's source (``prior_source``).

Classifier-free guidance: ``null_mask`` (``B,``) replaces a sample's phones by the learned null phone embedding
**and** its context by zeros (text and audio context are dropped together, as in Voicebox); ``frame_mask`` is
never dropped. ``cond=None`` is the null condition for the whole batch with every frame valid; for a padded
batch pass the condition dict with ``null_mask`` all true instead. The two parts can also be dropped apart
(:attr:`VoiceboxNet.condition_parts`, :meth:`VoiceboxNet.drop_condition`): ``cond["drop_text"]`` (``B,`` bool)
replaces the text features of its samples by the null (``e_f = cat[E_phone(null), 0, 0]``, ``mu = 0``: the null
phone path, whatever the options), ``cond["drop_prompt"]`` zeros their context only.

Voicebox's full size (:data:`VOICEBOX_FULL_SIZE`, :meth:`VoiceboxNet.voicebox_full`) is 24 layers, 16 heads,
``d_model`` 1024, feed-forward 4096: 332.5M parameters here, the paper's ~330M (``tests/test_voicebox_net.py``
counts them on the meta device). The default (``d_model`` 256, 8 layers, 4 heads, 100 mels, 128 phones) has 7.23M.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gf.nets.base import VelocityNet
from gf.nets.embeddings import IntervalEmbedding, SinusoidalTimeEmbedding, _null_rows, time_feature_scale

__all__ = ["VoiceboxNet", "VoiceboxTransformer", "TransformerLayer", "ConvPositionalEmbedding", "ConvNeXtBlock",
           "PhoneSequenceEncoder", "frame_phone_index", "phone_position_features", "VOICEBOX_FULL_SIZE"]

#: Voicebox's audio model (Le et al. 2023, sec. 5.1): 24 layers, 16 heads, 1024 dims, 4096 feed-forward, ~330M params.
VOICEBOX_FULL_SIZE: dict[str, int] = {"d_model": 1024, "num_layers": 24, "num_heads": 16, "ff_mult": 4}

_COND_KEYS = ("phones", "context", "frame_mask", "phone_ids", "durations", "phone_mask", "drop_text", "drop_prompt")

#: the conditioning options of :class:`VoiceboxNet` at their "off" values; one left there is not recorded in the
#: net's ``init_args``, so a net built without them records (and checkpoints) what it did before they existed
_OPTIONS_OFF: dict[str, Any] = {"text_encoder_layers": 0, "text_encoder_kernel": 7, "phone_position": False,
                                "prior": False}


def _zero_where_not(mask: Tensor, h: Tensor) -> Tensor:
    """``h`` (``B, S, C``) with the positions where ``mask`` (``B, S``) is false set to zero (NaN-safe)."""
    return torch.where(mask[..., None], h, torch.zeros((), dtype=h.dtype, device=h.device))


def frame_phone_index(durations: Tensor, num_frames: int) -> tuple[Tensor, Tensor]:
    """``(phone, offset)``, both ``(B, num_frames)`` long: the phone each frame lies in and the frame's index in it.

    With ``D = cumsum(durations)`` frame ``f`` lies in phone ``p(f) = #{q : D_q <= f}`` (zero-length phones hold no
    frame) at offset ``k = f - (D_p - d_p)``. Frames at or past ``D_{P-1}`` (padding) get the last phone, clamped,
    and a meaningless offset: callers mask them.
    """
    b, p = durations.shape
    ends = durations.long().cumsum(1).contiguous()
    frames = torch.arange(num_frames, device=durations.device).expand(b, num_frames).contiguous()
    phone = torch.searchsorted(ends, frames, right=True).clamp(max=max(p - 1, 0))
    start = (ends - durations.long()).gather(1, phone)
    return phone, frames - start


def phone_position_features(durations: Tensor, phone: Tensor, offset: Tensor, dtype: torch.dtype) -> Tensor:
    """``(B, T, 2)``: where each frame sits in its phone, ``[(k + 0.5) / d, log(1 + d)]`` for frame ``k`` of a phone
    of ``d`` frames (``phone`` / ``offset`` from :func:`frame_phone_index`; ``d`` floored at 1 for padded frames)."""
    d = durations.long().gather(1, phone).clamp(min=1).to(dtype)
    return torch.stack([(offset.to(dtype) + 0.5) / d, torch.log1p(d)], dim=-1)


class ConvNeXtBlock(nn.Module):
    """ConvNeXt block on a sequence ``(B, P, d)``: ``s + Linear(GELU(Linear_{ff_mult d}(LN(DWConv_k(s)))))``.

    As in F5-TTS's text embedding, without ConvNeXt-V2's global response normalization (module docstring). Padded
    positions (``mask`` false) are zeroed before the depthwise convolution, so the output at valid positions does not
    depend on the padding; the output at padded positions is meaningless. An even ``kernel_size`` drops the last
    output position to keep ``P``.
    """

    def __init__(self, dim: int, kernel_size: int = 7, ff_mult: int = 4) -> None:
        super().__init__()
        if kernel_size < 1:
            raise ValueError(f"ConvNeXtBlock: text_encoder_kernel must be >= 1, got {kernel_size}")
        self.dwconv = nn.Conv1d(dim, dim, kernel_size, padding=kernel_size // 2, groups=dim)
        self.norm = nn.LayerNorm(dim)
        self.pw1 = nn.Linear(dim, ff_mult * dim)
        self.pw2 = nn.Linear(ff_mult * dim, dim)

    def forward(self, s: Tensor, mask: Tensor | None = None) -> Tensor:
        if mask is not None:
            s = _zero_where_not(mask, s)
        y = self.dwconv(s.transpose(1, 2))[..., : s.shape[1]].transpose(1, 2)
        return s + self.pw2(F.gelu(self.pw1(self.norm(y))))


class PhoneSequenceEncoder(nn.Module):
    """``num_layers`` :class:`ConvNeXtBlock` over phone-sequence embeddings ``(B, P, d)``; zero at padded phones."""

    def __init__(self, dim: int, num_layers: int, kernel_size: int = 7, ff_mult: int = 4) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"PhoneSequenceEncoder: text_encoder_layers must be >= 1, got {num_layers}")
        self.blocks = nn.ModuleList([ConvNeXtBlock(dim, kernel_size, ff_mult) for _ in range(num_layers)])

    def forward(self, s: Tensor, mask: Tensor) -> Tensor:
        for block in self.blocks:
            s = block(s, mask)
        return _zero_where_not(mask, s)


@dataclass
class _Cond:
    """A validated condition dict of :class:`VoiceboxNet` (``None``: absent); ids are long, masks bool, on x's device."""

    phones: Tensor
    context: Tensor | None = None
    frame_mask: Tensor | None = None
    phone_ids: Tensor | None = None
    durations: Tensor | None = None
    phone_mask: Tensor | None = None
    drop_text: Tensor | None = None
    drop_prompt: Tensor | None = None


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
    ``"context"`` (``B, T, n_mels`` masked mel context, zeros where unknown; optional, default zeros),
    ``"frame_mask"`` (``B, T`` bool, ``True`` on valid frames, which come first; optional, default all valid),
    ``"phone_ids"`` / ``"durations"`` (``B, P`` long: the phone sequence and its frame counts, zeros at padding,
    ``durations`` summing to each sample's valid frames, checked on CPU as the ids are; required when
    :attr:`needs_phone_sequence`, else ignored),
    ``"phone_mask"`` (``B, P`` bool, the sequence's phones; optional, default: up to the last phone with a frame) and
    ``"drop_text"`` / ``"drop_prompt"`` (``B,`` bool, optional: drop that part of the condition, module docstring).
    The output has ``x``'s shape and is zero at padded frames.

    Args:
        n_mels: mel bins ``M``.
        num_phones: phone vocabulary size (ids ``0..num_phones-1``; row ``num_phones`` is the learned null).
        d_model, num_layers, num_heads, ff_mult: Transformer width, depth, heads, feed-forward multiplier.
        phone_dim: phone embedding width (default ``d_model // 2``).
        dropout: dropout in attention and feed-forward.
        conv_pos_kernel, conv_pos_groups: the convolutional positional embedding (Voicebox: 31, 16).
        two_time: a two-time net ``u(x, t, r)`` (MeanFlow, :mod:`gf.nets.base`).
        text_encoder_layers, text_encoder_kernel: ConvNeXt blocks (depthwise kernel ``text_encoder_kernel``,
            feed-forward ``ff_mult * phone_dim``) over the phone sequence, spread over frames by the durations
            (``0``: none, the frame's phone embedding alone; F5-TTS: 4 blocks of kernel 7).
        phone_position: add each frame's ``[(k + 0.5) / d, log(1 + d)]`` in its phone to the text features.
        prior: a head predicting each frame's mel mean ``mu`` from the text features (:meth:`prior_mel`), given to
            the flow as an input.
    """

    condition = "dict"  # gf.nets.base.condition_kind
    #: the parts of the condition that can be dropped apart (:meth:`drop_condition`, ``cond["drop_<part>"]``)
    condition_parts: tuple[str, ...] = ("text", "prompt")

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
        text_encoder_layers: int = 0,
        text_encoder_kernel: int = 7,
        phone_position: bool = False,
        prior: bool = False,
    ) -> None:
        super().__init__()
        self._forget_options_off()
        if d_model % 2:
            raise ValueError(f"VoiceboxNet: d_model must be even (sinusoidal time features), got {d_model}")
        if num_phones < 1:
            raise ValueError(f"VoiceboxNet: num_phones must be >= 1, got {num_phones}")
        if isinstance(text_encoder_layers, bool) or int(text_encoder_layers) != text_encoder_layers \
                or text_encoder_layers < 0:
            raise ValueError(f"VoiceboxNet: text_encoder_layers must be an integer >= 0 (0: no text encoder), got "
                             f"{text_encoder_layers!r}")
        if text_encoder_kernel < 1:
            raise ValueError(f"VoiceboxNet: text_encoder_kernel must be >= 1, got {text_encoder_kernel}")
        if text_encoder_kernel != 7 and not text_encoder_layers:
            raise ValueError(f"VoiceboxNet: text_encoder_kernel {text_encoder_kernel} is the kernel of the text "
                             "encoder's blocks, but text_encoder_layers is 0 (no encoder): set text_encoder_layers")
        phone_dim = d_model // 2 if phone_dim is None else phone_dim
        self.n_mels, self.num_phones, self.d_model = n_mels, num_phones, d_model
        self.phone_position, self.prior = bool(phone_position), bool(prior)
        self.text_dim = phone_dim + (2 if self.phone_position else 0)  # the width of the text features e_f
        self.phone_emb = nn.Embedding(num_phones + 1, phone_dim)  # row num_phones: the learned null phone
        if text_encoder_layers:
            self.text_encoder = PhoneSequenceEncoder(phone_dim, int(text_encoder_layers), text_encoder_kernel, ff_mult)
        if self.prior:
            self.prior_head = nn.Sequential(nn.Linear(self.text_dim, d_model), nn.GELU(), nn.Linear(d_model, n_mels))
        self.inp = nn.Linear(2 * n_mels + self.text_dim + (n_mels if self.prior else 0), d_model)
        self.conv_pos = ConvPositionalEmbedding(d_model, conv_pos_kernel, conv_pos_groups)
        self.time_emb = nn.Sequential(SinusoidalTimeEmbedding(d_model, scale=time_feature_scale(two_time)),
                                      nn.Linear(d_model, d_model), nn.SiLU(),
                                      nn.Linear(d_model, d_model))
        if two_time:  # a two-time net u(x, t, r) (gf.nets.base)
            self.interval_emb = IntervalEmbedding(d_model, d_model)
        self.transformer = VoiceboxTransformer(d_model, num_layers, num_heads, ff_mult, dropout)
        self.out = nn.Linear(d_model, n_mels)

    def _forget_options_off(self) -> None:
        """Drop the conditioning options left at their off values from the recorded ``init_args`` (:data:`_OPTIONS_OFF`)."""
        recorded = self.__dict__.get("_gf_init_args")
        if recorded is None:
            return
        for name, off in _OPTIONS_OFF.items():
            if name in recorded and type(recorded[name]) is type(off) and recorded[name] == off:
                del recorded[name]

    @classmethod
    def voicebox_full(cls, **overrides: Any) -> "VoiceboxNet":
        """Voicebox's full-size audio model (:data:`VOICEBOX_FULL_SIZE`, ~330M parameters); ``overrides`` win."""
        return cls(**{**VOICEBOX_FULL_SIZE, **overrides})

    # --- options ----------------------------------------------------------------------------------------------
    @property
    def text_encoder_layers(self) -> int:
        encoder = self._modules.get("text_encoder")
        return 0 if encoder is None else len(encoder.blocks)

    @property
    def needs_phone_sequence(self) -> bool:
        """Whether the condition must carry ``phone_ids`` and ``durations`` (a text encoder, position or prior)."""
        return self.text_encoder_layers > 0 or self.phone_position or self.prior

    def _sequence_options(self) -> str:
        on = [f"text_encoder_layers={self.text_encoder_layers}"] if self.text_encoder_layers else []
        on += ["phone_position=True"] if self.phone_position else []
        on += ["prior=True"] if self.prior else []
        return ", ".join(on)

    def drop_condition(self, cond: dict[str, Any] | None, parts: str | Sequence[str]) -> dict[str, Any] | None:
        """A shallow copy of ``cond`` with ``cond["drop_<part>"]`` all true for each of ``parts``
        (:attr:`condition_parts`: ``"text"`` drops the text features, ``"prompt"`` the context) and every other
        part's key as given (false where absent), so the conditions of one guided step
        (:mod:`gf.guidance.parts`) have the same keys; ``None`` stays ``None`` (the null condition drops both)."""
        parts = (parts,) if isinstance(parts, str) else tuple(parts)
        unknown = [p for p in parts if p not in self.condition_parts]
        if unknown:
            raise ValueError(f"VoiceboxNet: unknown condition part(s) {unknown}; expected some of "
                             f"{list(self.condition_parts)}")
        if cond is None:
            return None
        if not isinstance(cond, dict) or "phones" not in cond:
            raise ValueError("VoiceboxNet.drop_condition: cond must be None or a dict with 'phones' (B, T)")
        phones = cond["phones"]
        out = dict(cond)
        for part in self.condition_parts:  # every part's key, each time: the conditions of one guided step stack
            key = f"drop_{part}"
            given = cond.get(key)
            keep = torch.zeros(phones.shape[0], dtype=torch.bool, device=phones.device) if given is None else \
                given.to(device=phones.device, dtype=torch.bool)
            out[key] = torch.ones_like(keep) if part in parts else keep
        return out

    # --- the condition ----------------------------------------------------------------------------------------
    def _condition(self, cond: Any, x: Tensor) -> _Cond:
        """The validated condition dict (:class:`_Cond`; ``None`` entries when absent)."""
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
        self._check_ids(phones, "phones")
        c = _Cond(phones, context, frame_mask, drop_text=self._drop_flag(cond, "drop_text", b, x.device),
                  drop_prompt=self._drop_flag(cond, "drop_prompt", b, x.device))
        if self.needs_phone_sequence:
            c.phone_ids, c.durations, c.phone_mask = self._phone_sequence(cond, frame_mask, b, t, x.device)
        return c

    def _check_ids(self, ids: Tensor, key: str) -> None:
        """Phone ids in ``[0, num_phones)``; checked on CPU only (on an accelerator the check would sync every forward)."""
        if ids.device.type == "cpu" and ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.num_phones):
            raise ValueError(f"VoiceboxNet: cond['{key}'] ids must be in [0, {self.num_phones - 1}] (num_phones="
                             f"{self.num_phones}), got [{int(ids.min())}, {int(ids.max())}]")

    @staticmethod
    def _drop_flag(cond: dict[str, Any], key: str, b: int, device) -> Tensor | None:
        """``cond[key]`` as a ``(B,)`` bool tensor on ``device`` (``None`` when absent)."""
        flag = cond.get(key)
        if flag is None:
            return None
        flag = torch.as_tensor(flag, device=device)
        if flag.shape != (b,):
            raise ValueError(f"VoiceboxNet: cond['{key}'] must be a ({b},) bool tensor, got shape {tuple(flag.shape)}")
        return flag.to(torch.bool)

    def _phone_sequence(self, cond: dict[str, Any], frame_mask: Tensor | None, b: int, t: int,
                        device) -> tuple[Tensor, Tensor, Tensor]:
        """Validated ``(phone_ids, durations, phone_mask)``, each ``(B, P)``, zero (false) at padded phones."""
        for key, what in (("phone_ids", "phone ids of the sequence"), ("durations", "frames per phone")):
            if cond.get(key) is None:
                raise ValueError(f"VoiceboxNet: cond needs '{key}' (B, P) long {what} (zeros at padding): the net "
                                 f"was built with {self._sequence_options()}")
        ids, dur = cond["phone_ids"].to(device).long(), cond["durations"].to(device).long()
        if ids.ndim != 2 or ids.shape[0] != b:
            raise ValueError(f"VoiceboxNet: cond['phone_ids'] must have shape ({b}, P), got {tuple(ids.shape)}")
        if dur.shape != ids.shape:
            raise ValueError(f"VoiceboxNet: cond['durations'] must have phone_ids' shape {tuple(ids.shape)}, got "
                             f"{tuple(dur.shape)}")
        mask = cond.get("phone_mask")
        if mask is None:  # up to the last phone that holds a frame
            pos = torch.arange(1, ids.shape[1] + 1, device=device)
            count = (pos * (dur > 0)).amax(1, keepdim=True) if ids.shape[1] else torch.zeros(b, 1, device=device)
            mask = pos[None, :] <= count
        else:
            if mask.shape != ids.shape:
                raise ValueError(f"VoiceboxNet: cond['phone_mask'] must have phone_ids' shape {tuple(ids.shape)}, got "
                                 f"{tuple(mask.shape)}")
            mask = mask.to(device=device, dtype=torch.bool)
        zero = torch.zeros((), dtype=torch.long, device=device)
        ids, dur = torch.where(mask, ids, zero), torch.where(mask, dur, zero)
        self._check_ids(ids, "phone_ids")
        if dur.device.type == "cpu":  # checked on CPU only, as the ids are
            self._check_durations(dur, frame_mask, b, t)
        return ids, dur, mask

    @staticmethod
    def _check_durations(dur: Tensor, frame_mask: Tensor | None, b: int, t: int) -> None:
        """Durations ``>= 0`` summing to each sample's valid frames, which must come first."""
        if dur.numel() and int(dur.min()) < 0:
            raise ValueError(f"VoiceboxNet: cond['durations'] must be >= 0, got a minimum of {int(dur.min())}")
        valid = torch.full((b,), t, dtype=torch.long) if frame_mask is None else frame_mask.sum(1).cpu()
        total = dur.sum(1).cpu()
        bad = torch.nonzero(total != valid).flatten()
        if bad.numel():
            i = int(bad[0])
            raise ValueError(f"VoiceboxNet: cond['durations'] of sample {i} sum to {int(total[i])} frames but it has "
                             f"{int(valid[i])} valid frames (frame_mask, or T={t} without one); the durations must "
                             "sum to each sample's valid frames")
        if frame_mask is not None:
            prefix = torch.arange(t)[None, :] < valid[:, None]
            if not torch.equal(frame_mask.cpu(), prefix):
                raise ValueError("VoiceboxNet: cond['frame_mask'] must mark each sample's first frames (valid frames "
                                 "first, then padding) when the durations spread the phones over frames")

    # --- text features ----------------------------------------------------------------------------------------
    def _frame_text(self, c: _Cond, x: Tensor) -> Tensor:
        """The text features ``e_f`` (``B, T, text_dim``) of every sample, none dropped; zero at padded frames (a net
        that :attr:`needs_phone_sequence`)."""
        phone, offset = frame_phone_index(c.durations, x.shape[1])
        encoder = self._modules.get("text_encoder")
        if encoder is not None:
            s = encoder(self.phone_emb(c.phone_ids).to(x.dtype), c.phone_mask)
            e = s.gather(1, phone[..., None].expand(-1, -1, s.shape[-1]))
        else:
            e = self.phone_emb(c.phones).to(x.dtype)
        if self.phone_position:
            e = torch.cat([e, phone_position_features(c.durations, phone, offset, x.dtype)], dim=-1)
        return e if c.frame_mask is None else _zero_where_not(c.frame_mask, e)

    def _null_text(self, like: Tensor) -> Tensor:
        """The text features of a dropped sample, ``(text_dim,)``: the null phone's embedding, zero position."""
        null = self.phone_emb.weight[self.num_phones].to(like.dtype)
        if self.phone_position:
            null = torch.cat([null, torch.zeros(2, dtype=like.dtype, device=like.device)])
        return null

    def _prior(self, text: Tensor, frame_mask: Tensor | None) -> Tensor:
        """``mu = prior_head(e)`` (``B, T, n_mels``), zero at padded frames."""
        mu = self.prior_head(text)
        return mu if frame_mask is None else _zero_where_not(frame_mask, mu)

    def prior_mel(self, cond: dict[str, Any]) -> Tensor:
        """The prior's mel mean ``mu`` (``B, T, n_mels``) of the condition's text, zero at padded frames.

        Needs ``phones``, ``phone_ids`` and ``durations`` (and ``frame_mask`` for a padded batch); the context and the
        drop keys are not read (they change what the flow sees, not the text's prior)."""
        if not self.prior:
            raise ValueError("VoiceboxNet.prior_mel: the net was built with prior=False; set "
                             "model.init_args.net.init_args.prior: true")
        if not isinstance(cond, dict) or "phones" not in cond:
            raise ValueError("VoiceboxNet.prior_mel: cond must be a dict with 'phones' (B, T), 'phone_ids' and "
                             "'durations' (B, P)")
        w = self.phone_emb.weight
        like = torch.zeros(*cond["phones"].shape, self.n_mels, dtype=w.dtype, device=w.device)
        c = self._condition({k: v for k, v in cond.items() if k != "context"}, like)
        return self._prior(self._frame_text(c, like), c.frame_mask)

    def _text_input(self, c: _Cond | None, drop: Tensor, x: Tensor) -> Tensor:
        """The text block of the input projection, ``(B, T, text_dim [+ n_mels])``: ``e_f`` (and ``mu``), with the
        null text features (and ``mu = 0``) for the samples in ``drop``."""
        b, n = x.shape[:2]
        null = self._null_text(x).expand(b, n, -1)
        if c is None:
            return null if not self.prior else torch.cat([null, torch.zeros_like(x)], dim=-1)
        e = self._frame_text(c, x)
        text = torch.where(drop[:, None, None], null, e)
        if not self.prior:
            return text
        mu = self._prior(e, c.frame_mask)
        mu = torch.where(drop[:, None, None], torch.zeros((), dtype=mu.dtype, device=mu.device), mu)
        return torch.cat([text, mu.to(x.dtype)], dim=-1)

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
        c = None if cond is None else self._condition(cond, x)
        phones, context, frame_mask = (None, None, None) if c is None else (c.phones, c.context, c.frame_mask)
        null = _null_rows(null_mask, cond is None, b, x.device)
        drop_text = null if c is None or c.drop_text is None else null | c.drop_text
        drop_prompt = null if c is None or c.drop_prompt is None else null | c.drop_prompt
        zero = torch.zeros((), dtype=x.dtype, device=x.device)
        context = zero.expand_as(x) if context is None else torch.where(drop_prompt[:, None, None], zero,
                                                                        context.to(x.dtype))
        if frame_mask is not None:  # padded frames may hold anything (even NaN): zero them before any arithmetic
            x = torch.where(frame_mask[..., None], x, zero)
            context = torch.where(frame_mask[..., None], context, zero)

        if self.needs_phone_sequence:
            text = self._text_input(c, drop_text, x)
        else:  # the frame's phone embedding, the null phone where dropped
            null_id = torch.full((), self.num_phones, dtype=torch.long, device=x.device)
            phones = null_id.expand(b, n) if phones is None else torch.where(drop_text[:, None], null_id, phones)
            text = self.phone_emb(phones).to(x.dtype)
        h = self.inp(torch.cat([x, context, text], dim=-1))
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
