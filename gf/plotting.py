"""Figures of samples across guidance weights: scatter plots for 2-D data, image grids for images."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_samples(samples: Tensor, guidance: Sequence[float], cond: Tensor | None, path: str | Path,
                 nfe: Sequence[int] | None = None, title: str = "", per_class: int = 8) -> Path:
    """One PNG of ``samples`` shaped ``(W, N, *shape)`` for ``W`` guidance weights.

    2-D points: one scatter panel per weight, coloured by ``cond``. Images ``(C, H, W)``: one row per condition
    value and one block of ``per_class`` columns per weight (the first ``per_class`` samples of that condition,
    the same noise in every block), so the loss of diversity as ``w`` grows is visible.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt = _mpl()
    if samples.ndim == 3 and samples.shape[-1] == 2:
        _scatter(plt, samples, guidance, cond, path, nfe, title)
    elif samples.ndim == 5:
        _image_grid(plt, samples, guidance, cond, path, nfe, title, per_class)
    else:
        raise ValueError(f"cannot plot samples of shape {tuple(samples.shape)}: expected (W, N, 2) or (W, N, C, H, W)")
    return path


def _w(w) -> str:
    return f"{w:g}" if isinstance(w, (int, float)) else str(w)


def _scatter(plt, samples, guidance, cond, path, nfe, title):
    n_w = samples.shape[0]
    fig, axes = plt.subplots(1, n_w, figsize=(3.2 * n_w, 3.4), squeeze=False)
    lim = float(samples.abs().quantile(0.995)) * 1.1 + 1e-6
    for i, ax in enumerate(axes[0]):
        pts = samples[i].cpu()
        c = cond.cpu().numpy() if cond is not None else None
        n_cls = int(c.max()) + 1 if c is not None and c.size else 1
        cmap = "tab10" if n_cls <= 10 else ("tab20" if n_cls <= 20 else "turbo")
        ax.scatter(pts[:, 0], pts[:, 1], c=c, s=2, cmap=cmap if c is not None else None,
                   vmin=0, vmax=max(n_cls - 1, 9) if n_cls <= 10 else n_cls - 1, alpha=0.6)
        label = f"w = {_w(guidance[i])}" + (f"  (NFE {nfe[i]:g})" if nfe is not None else "")
        ax.set_title(label)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _image_grid(plt, samples, guidance, cond, path, nfe, title, per_class):
    from torchvision.utils import make_grid

    n_w = samples.shape[0]
    if cond is not None:
        values = torch.unique(cond.cpu())
        rows = [torch.nonzero(cond.cpu() == v).flatten()[:per_class] for v in values]
    else:
        values, rows = None, [torch.arange(min(8 * per_class, samples.shape[1]))[r::8] for r in range(8)]
    k = max(len(r) for r in rows)
    fig, axes = plt.subplots(1, n_w, figsize=(0.42 * k * n_w + 0.6, 0.42 * len(rows) + 0.8), squeeze=False)
    for i in range(n_w):
        tiles = []
        for idx in rows:
            row = samples[i, idx].float().cpu()
            if len(idx) < k:  # pad a class with fewer samples
                row = torch.cat([row, torch.full((k - len(idx), *row.shape[1:]), -1.0)])
            tiles.append(row)
        grid = make_grid(((torch.cat(tiles).clamp(-1, 1) + 1) / 2), nrow=k, padding=1, pad_value=1.0)
        img = grid.permute(1, 2, 0).numpy()
        ax = axes[0][i]
        ax.imshow(img[..., 0] if samples.shape[2] == 1 else img, cmap="gray" if samples.shape[2] == 1 else None,
                  vmin=0, vmax=1)
        ax.set_xticks([])
        h = img.shape[0] / len(rows)
        if i == 0 and values is not None:
            ax.set_yticks([h * (r + 0.5) for r in range(len(rows))], [str(int(v)) for v in values], fontsize=7)
        else:
            ax.set_yticks([])
        label = f"w = {_w(guidance[i])}" + (f" (NFE {nfe[i]:g})" if nfe is not None else "")
        ax.set_title(label, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)
