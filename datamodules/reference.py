"""Reference images for evaluation (:class:`gf.evaluation.data.ReferenceImages`): batching a stream of images and
fingerprinting the files it comes from, shared by the image DataModules."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import torch
from torch import Tensor

__all__ = ["batched_images", "file_fingerprint", "tensor_fingerprint", "SPLITS"]

SPLITS = ("train", "val")


def check_split(split: str, owner: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"{owner}.reference_images: split must be one of {', '.join(SPLITS)}, got {split!r}")
    return split


def batched_images(items: Iterable[tuple[Tensor, int | Tensor]], n: int | None,
                   batch_size: int) -> Iterator[tuple[Tensor, Tensor]]:
    """``(images (B, C, H, W), labels (B,))`` batches of at most ``batch_size`` from a stream of ``(image, label)``
    items or of ``(images, labels)`` blocks, stopping after ``n`` images (all when ``None``)."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    xs: list[Tensor] = []
    ys: list[Tensor] = []
    held = seen = 0
    for x, y in items:
        x = torch.as_tensor(x)
        y = torch.as_tensor(y).reshape(-1)
        if x.ndim == 3:
            x = x[None]
        if n is not None:
            x, y = x[: n - seen], y[: n - seen]
        xs.append(x)
        ys.append(y)
        held += x.shape[0]
        seen += x.shape[0]
        while held >= batch_size:
            bx, by = torch.cat(xs), torch.cat(ys)
            yield bx[:batch_size], by[:batch_size]
            xs, ys = [bx[batch_size:]], [by[batch_size:]]
            held -= batch_size
        if n is not None and seen >= n:
            break
    if held:
        yield torch.cat(xs), torch.cat(ys)


def file_fingerprint(name: str, paths: Sequence[str | os.PathLike], head: int = 1 << 20) -> str:
    """``NAME-HASH``: a hash of the files' names, sizes and first and last ``head`` bytes (reading a 15 GB data set
    whole would take minutes; a changed, truncated or replaced file changes its size or its ends)."""
    h = hashlib.sha1()
    for p in paths:
        p = Path(p)
        size = p.stat().st_size
        h.update(f"{p.name}|{size}|".encode())
        with open(p, "rb") as f:
            h.update(f.read(head))
            if size > head:
                f.seek(max(head, size - head))
                h.update(f.read(head))
    return f"{name}-{h.hexdigest()[:12]}"


def tensor_fingerprint(name: str, x: Tensor) -> str:
    """``NAME-HASH`` of a tensor's values (an in-memory data set)."""
    return f"{name}-{hashlib.sha1(x.detach().cpu().contiguous().numpy().tobytes()).hexdigest()[:12]}"
