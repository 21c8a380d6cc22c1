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
        args = self.scale * t.float()[:, None] * self.freqs[None, :]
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
