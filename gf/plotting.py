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
                 nfe: Sequence[int] | None = None, title: str = "") -> Path:
    """One PNG of ``samples`` shaped ``(W, N, *shape)`` for ``W`` guidance weights.

    2-D points: one scatter panel per weight, coloured by ``cond``. Images ``(C, H, W)``: a grid with one
    column block per weight and one row per condition (the first sample of each condition value).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt = _mpl()
    if samples.ndim == 3 and samples.shape[-1] == 2:
        _scatter(plt, samples, guidance, cond, path, nfe, title)
    elif samples.ndim == 5:
        _image_grid(plt, samples, guidance, cond, path, nfe, title)
    else:
        raise ValueError(f"cannot plot samples of shape {tuple(samples.shape)}: expected (W, N, 2) or (W, N, C, H, W)")
    return path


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
        label = f"w = {guidance[i]:g}" + (f"  (NFE {nfe[i]})" if nfe is not None else "")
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


def _image_grid(plt, samples, guidance, cond, path, nfe, title):
    n_w = samples.shape[0]
    if cond is not None:
        values = torch.unique(cond.cpu())
        rows = [int(torch.nonzero(cond.cpu() == v)[0]) for v in values]
    else:
        values, rows = None, list(range(min(8, samples.shape[1])))
    fig, axes = plt.subplots(len(rows), n_w, figsize=(1.3 * n_w, 1.3 * len(rows)), squeeze=False)
    for r, idx in enumerate(rows):
        for i in range(n_w):
            img = ((samples[i, idx].float().clamp(-1, 1) + 1) / 2).permute(1, 2, 0).cpu().numpy()
            ax = axes[r][i]
            ax.imshow(img[..., 0] if img.shape[-1] == 1 else img, cmap="gray" if img.shape[-1] == 1 else None)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"w={guidance[i]:g}", fontsize=8)
            if i == 0 and values is not None:
                ax.set_ylabel(str(int(values[r])), fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
