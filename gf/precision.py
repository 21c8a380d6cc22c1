"""Numerical precision: bf16 where the machine runs it natively (``auto``), and the network's forwards in fp32 or
under bf16 autocast while sampling.

**auto.** ``trainer.precision: auto`` (``gf fit``, :class:`gf.trainer.GFTrainer`) and ``sampling: {precision: auto}``
resolve to bf16 (``bf16-mixed`` / ``"bf16"``) where the device has bf16 arithmetic -- a CUDA GPU with bf16
(``torch.cuda.is_bf16_supported()``), or a CPU with ``avx512_bf16`` or ``amx_bf16`` (x86) or ``bf16`` (Arm) in
``/proc/cpuinfo`` -- and to fp32 (``32-true`` / ``"32"``) elsewhere: on a CPU without them bf16 is emulated and
ran 10-20x slower than fp32 here. A module's ``sampling.precision`` left unset follows the trainer's during ``gf
fit`` (fp32 outside a fit), and the checkpoint records what was chosen (``checkpoint["gf_precision"]``).

Training precision is Lightning's ``trainer.precision`` (``32-true``, ``bf16-mixed``); the rest of this module is
the sampling side. ``"bf16"`` runs each network evaluation under ``torch.autocast(device, torch.bfloat16)``:
matrix products and convolutions run in bf16, normalisations and reductions in fp32 (autocast's op lists).
The solver's state and arithmetic stay fp32, because ``x + dt * u`` promotes the bf16 velocity to fp32, so
only the field is rounded (bf16 keeps 8 significant bits: a relative error of about ``2^-9`` per operation).
Its effect on samples and metrics is measured in ``bench/precision.py``.
"""

from __future__ import annotations

import contextlib
from typing import ContextManager

import torch

__all__ = ["SAMPLE_PRECISIONS", "check_precision", "sampling_autocast", "cpu_native_bf16", "native_bf16",
           "resolve_sample_precision", "resolve_training_precision"]

#: precisions of :meth:`gf.module.GuidedFlowModule.sample` (``auto``: :func:`resolve_sample_precision`)
SAMPLE_PRECISIONS = ("32", "bf16", "auto")


def cpu_native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool | None:
    """Whether this CPU has bf16 arithmetic (x86 ``avx512_bf16`` or ``amx_bf16``, Arm ``bf16``; ``None``: not known
    here, e.g. not Linux). Without it, bf16 autocast on the CPU is emulated, and is slower than fp32."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16", "bf16"})
    except OSError:
        pass
    return None


def native_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` (``cpu``, ``cuda``, ``cuda:1``, ``mps``) runs bf16 natively (module docstring)."""
    kind = torch.device(device).type
    if kind == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if kind == "cpu":
        return cpu_native_bf16() is True
    return False


def resolve_sample_precision(precision: str | None, device: torch.device | str) -> str:
    """``"bf16"`` or ``"32"`` for a module's ``sampling.precision``: ``auto`` by the device (:func:`native_bf16`), ``None``
    (unset, outside a fit) fp32, the others as given."""
    if precision is None:
        return "32"
    precision = check_precision(precision)
    if precision == "auto":
        return "bf16" if native_bf16(device) else "32"
    return precision


def resolve_training_precision(precision, accelerator: str = "auto") -> tuple[object, str]:
    """``(Lightning precision, why)`` for a ``trainer.precision``: ``auto`` is ``bf16-mixed`` on a device with
    native bf16 (the first CUDA GPU for ``accelerator`` ``gpu``/``cuda``/``auto``, else the CPU), ``32-true``
    elsewhere; any other value is returned as it is (with an empty reason)."""
    if precision != "auto":
        return precision, ""
    acc = str(accelerator or "auto").lower()
    device = "cuda" if acc in ("gpu", "cuda", "auto") and torch.cuda.is_available() else ("mps" if acc == "mps" else "cpu")
    if native_bf16(device):
        where = torch.cuda.get_device_name(0) if device == "cuda" else "this CPU (avx512_bf16/amx_bf16)"
        return "bf16-mixed", f"bf16 is native on {where}"
    why = {"cuda": "this GPU has no bf16", "mps": "bf16 autocast is not used on MPS"}.get(
        device, "this CPU has no bf16 arithmetic (no avx512_bf16/amx_bf16), where bf16 is emulated and 10-20x slower")
    return "32-true", why


def check_precision(precision: str, what: str = "sample precision") -> str:
    """``precision`` as one of :data:`SAMPLE_PRECISIONS` (``32``, ``bf16``, ``auto``), else a ``ValueError``
    naming it."""
    p = str(precision)
    if p not in SAMPLE_PRECISIONS:
        raise ValueError(f"{what} must be one of {', '.join(SAMPLE_PRECISIONS)}; got {precision!r}")
    return p


def sampling_autocast(precision: str, device: torch.device) -> ContextManager:
    """The context the network's forwards run in: nothing for ``"32"``, bf16 autocast on ``device`` for ``"bf16"``
    (``auto``: :func:`resolve_sample_precision`)."""
    if resolve_sample_precision(precision, device) == "32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
