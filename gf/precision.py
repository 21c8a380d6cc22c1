"""Numerical precision of sampling: the network's forwards in fp32 or under bf16 autocast.

Training precision is Lightning's ``trainer.precision`` (``32-true``, ``bf16-mixed``); this module is the
sampling side. ``"bf16"`` runs each network evaluation under ``torch.autocast(device, torch.bfloat16)``:
matrix products and convolutions run in bf16, normalisations and reductions in fp32 (autocast's op lists).
The solver's state and arithmetic stay fp32, because ``x + dt * u`` promotes the bf16 velocity to fp32, so
only the field is rounded (bf16 keeps 8 significant bits: a relative error of about ``2^-9`` per operation).
Its effect on samples and metrics is measured in ``bench/precision.py``.
"""

from __future__ import annotations

import contextlib
from typing import ContextManager

import torch

__all__ = ["SAMPLE_PRECISIONS", "check_precision", "sampling_autocast"]

#: precisions of :meth:`gf.module.GuidedFlowModule.sample`
SAMPLE_PRECISIONS = ("32", "bf16")


def check_precision(precision: str, what: str = "sample precision") -> str:
    """``precision`` as one of :data:`SAMPLE_PRECISIONS` (``32``, ``bf16``), else a ``ValueError`` naming it."""
    p = str(precision)
    if p not in SAMPLE_PRECISIONS:
        raise ValueError(f"{what} must be one of {', '.join(SAMPLE_PRECISIONS)}; got {precision!r}")
    return p


def sampling_autocast(precision: str, device: torch.device) -> ContextManager:
    """The context the network's forwards run in: nothing for ``"32"``, bf16 autocast on ``device`` for ``"bf16"``."""
    if check_precision(precision) == "32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
