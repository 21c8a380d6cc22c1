"""A small residual MLP velocity field for low-dimensional data (the toy 2-D example)."""

from __future__ import annotations

from typing import Any

from torch import Tensor, nn

from gf.nets.base import VelocityNet
from gf.nets.embeddings import ClassEmbedding, IntervalEmbedding, SinusoidalTimeEmbedding, time_feature_scale


class _ResBlock(nn.Module):
    def __init__(self, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.lin1, self.lin2 = nn.Linear(width, width), nn.Linear(width, width)
        self.emb = nn.Linear(width, width)
        self.act = nn.SiLU()

    def forward(self, h: Tensor, emb: Tensor) -> Tensor:
        z = self.act(self.lin1(self.norm(h)) + self.emb(emb))
        return h + self.lin2(z)


class MLPVelocityNet(VelocityNet):
    """``u(t, x, y)`` for flat data ``x`` of shape ``(B, dim)`` with class labels ``y`` in ``0..num_classes-1``.

    Time (sinusoidal + MLP) and class (learned table with a null row) embeddings are summed and added in
    every residual block.
    """

    condition = "class"  # gf.nets.base.condition_kind (no class embedding: "none")

    def __init__(self, dim: int = 2, num_classes: int = 3, width: int = 128, depth: int = 3,
                 two_time: bool = False) -> None:
        super().__init__()
        self.dim = dim
        self.time = nn.Sequential(SinusoidalTimeEmbedding(width, scale=time_feature_scale(two_time)),
                                  nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.cls = ClassEmbedding(num_classes, width)
        self.inp = nn.Linear(dim, width)
        self.blocks = nn.ModuleList([_ResBlock(width) for _ in range(depth)])
        self.out = nn.Sequential(nn.LayerNorm(width), nn.SiLU(), nn.Linear(width, dim))
        if two_time:  # a two-time net u(x, t, r) (gf.nets.base)
            self.interval_emb = IntervalEmbedding(width, width)

    def forward(self, t: Tensor, x: Tensor, cond: Any = None, null_mask: Tensor | None = None,
                r: Tensor | None = None) -> Tensor:
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"MLPVelocityNet expects x of shape (B, {self.dim}), got {tuple(x.shape)}")
        emb = self.time(self.batch_time(t, x)) + self.cls(cond, null_mask, batch=x.shape[0])
        extra = self.interval_term(t, r, x)
        if extra is not None:
            emb = emb + extra
        h = self.inp(x)
        for block in self.blocks:
            h = block(h, emb)
        return self.out(h)
