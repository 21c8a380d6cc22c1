"""Time and condition embeddings. Condition embeddings own the learned null token (``algo:training``)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class SinusoidalTimeEmbedding(nn.Module):
    """Transformer-style sinusoidal features of ``scale * t`` (``t`` in [0, 1]), shape ``(B, dim)``."""

    def __init__(self, dim: int, scale: float = 1000.0, max_period: float = 10000.0) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"SinusoidalTimeEmbedding needs an even dim, got {dim}")
        self.dim, self.scale = dim, scale
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(max_period) * torch.arange(half) / half), persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        args = self.scale * t.to(torch.promote_types(t.dtype, torch.float32))[:, None] * self.freqs[None, :]
        return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def _null_rows(null_mask: Tensor | None, cond_is_none: bool, batch: int, device) -> Tensor:
    if cond_is_none:
        return torch.ones(batch, dtype=torch.bool, device=device)
    if null_mask is None:
        return torch.zeros(batch, dtype=torch.bool, device=device)
    if null_mask.shape != (batch,):
        raise ValueError(f"null_mask must have shape ({batch},), got {tuple(null_mask.shape)}")
    return null_mask.to(device=device, dtype=torch.bool)


class ClassEmbedding(nn.Module):
    """Embedding of class labels ``0..num_classes-1`` plus a learned null class (row ``num_classes``)."""

    def __init__(self, num_classes: int, dim: int) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.table = nn.Embedding(num_classes + 1, dim)

    def forward(self, cond: Tensor | None, null_mask: Tensor | None = None, batch: int | None = None) -> Tensor:
        if cond is not None:
            cond = cond.long().reshape(-1)
            # checked on CPU only: on an accelerator the check would sync every forward (and an out-of-range
            # index fails in the embedding kernel anyway)
            if cond.device.type == "cpu" and cond.numel() and (int(cond.min()) < 0 or int(cond.max()) >= self.num_classes):
                raise ValueError(
                    f"class labels must be in [0, {self.num_classes - 1}], got [{int(cond.min())}, {int(cond.max())}]"
                )
            batch = cond.shape[0]
        if batch is None:
            raise ValueError("ClassEmbedding needs batch= when cond is None")
        device = self.table.weight.device
        null = _null_rows(null_mask, cond is None, batch, device)
        idx = torch.full((batch,), self.num_classes, dtype=torch.long, device=device)
        if cond is not None:
            idx = torch.where(null, idx, cond.to(device))
        return self.table(idx)


class VectorEmbedding(nn.Module):
    """MLP embedding of a continuous condition vector ``(B, in_dim)`` with a learned null embedding."""

    def __init__(self, in_dim: int, dim: int, hidden: int = 256, layers: int = 2) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        d = in_dim
        for _ in range(layers - 1):
            mods += [nn.Linear(d, hidden), nn.SiLU()]
            d = hidden
        mods.append(nn.Linear(d, dim))
        self.mlp = nn.Sequential(*mods)
        self.null = nn.Parameter(torch.zeros(dim))
        self.in_dim = in_dim

    def forward(self, cond: Tensor | None, null_mask: Tensor | None = None, batch: int | None = None) -> Tensor:
        if cond is None:
            if batch is None:
                raise ValueError("VectorEmbedding needs batch= when cond is None")
            return self.null.expand(batch, -1)
        cond = cond.reshape(cond.shape[0], -1).to(self.null.dtype)
        if cond.shape[1] != self.in_dim:
            raise ValueError(f"condition must have {self.in_dim} features, got {cond.shape[1]}")
        null = _null_rows(null_mask, False, cond.shape[0], cond.device)
        return torch.where(null[:, None], self.null.expand(cond.shape[0], -1), self.mlp(cond))


#: the scale of a two-time net's time features (``SinusoidalTimeEmbedding(scale=...)`` of ``t`` and of ``h = r - t``).
#: MeanFlow's target differentiates the net in ``t`` (:mod:`gf.training.meanflow`): at the one-time nets' ``1000 t``
#: the features' derivative is ~1000 and the ``r != t`` samples' targets swamp the loss (on two 2-D Gaussians, 600
#: steps: one jump's sample spread 0.20 at scale 1000, as one Euler step's 0.20, against 0.28 at 30 and 0.33 at 1;
#: the data's is 0.5). One-time nets keep 1000.
TWO_TIME_SCALE = 1.0


def time_feature_scale(two_time: bool) -> float:
    """The scale of a net's sinusoidal time features: :data:`TWO_TIME_SCALE` for a two-time net, else 1000."""
    return TWO_TIME_SCALE if two_time else 1000.0


class IntervalEmbedding(nn.Module):
    """Embedding of a two-time net's interval ``h = r - t`` (MeanFlow's ``u(x, t, r)``, :mod:`gf.training.meanflow`):
    sinusoidal features of ``h``, a hidden layer, and an output layer initialised to zero, so a net that gains it
    starts as the one-time net it extends (``u(x, t, r) = u(x, t)`` at initialisation, for every ``r``)."""

    def __init__(self, freq_dim: int, out_dim: int, hidden: int | None = None, act: type[nn.Module] = nn.SiLU) -> None:
        super().__init__()
        hidden = out_dim if hidden is None else hidden
        self.mlp = nn.Sequential(SinusoidalTimeEmbedding(freq_dim, scale=TWO_TIME_SCALE), nn.Linear(freq_dim, hidden),
                                 act(),
                                 nn.Linear(hidden, out_dim))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, h: Tensor) -> Tensor:
        return self.mlp(h)
