"""Guidance schedules ``w(t)``: the guidance weight as a function of flow time (beyond the paper).

The paper guides with one constant ``w`` for the whole integration (``e:tilde_ut``). A schedule gives the
weight at each evaluation of the field instead::

    u~_t(x | y) = (1 - w(t)) u_t(x | null) + w(t) u_t(x | y)

with ``t`` in ``gf``'s flow time (``t = 0`` noise, ``t = 1`` data) and ``w(t) = 1`` meaning unguided at
that time. Wherever ``w(t) = 1`` the sampler evaluates only the conditional field (no null forward); the
NFE rule of :mod:`gf.sampling.ode` is unchanged (one evaluation of the guided field is one NFE, whatever it costs).

* :class:`ConstantGuidance` ``w``: the paper's setting (a plain number means the same).
* :class:`IntervalGuidance` ``w`` on ``[t_lo, t_hi]`` and ``1`` elsewhere: guidance in a limited interval
  (Kynkäänniemi et al. 2024, "Applying guidance in a limited interval improves sample and distribution
  quality in diffusion models"; they give the interval in noise levels sigma, here it is in flow time).
* :class:`LinearGuidance` a ramp from ``w_start`` at ``t_start`` to ``w_end`` at ``t_end`` (constant outside).

Specs as strings, for configs and the command line (:func:`parse_guidance`)::

    "2.0"                    ConstantGuidance(2.0)       (returned as the float 2.0)
    "interval:2.0:0.2:0.8"   IntervalGuidance(2.0, 0.2, 0.8)
    "linear:3.0:1.0"         LinearGuidance(3.0, 1.0)    (w = 3 at t = 0 down to w = 1 at t = 1)
    "linear:3.0:1.0:0.1:0.9" LinearGuidance(3.0, 1.0, 0.1, 0.9)
    "parts:text=2:prompt=1.5" one weight per condition part (gf.guidance.parts.PartGuidance; not a w(t))

**Range of w.** Any finite weight is accepted: ``w = 1`` is unguided, ``w = 0`` the unconditional field, ``w > 1``
the paper's guidance (its experiments use ``w >= 1``), ``0 < w < 1`` interpolates towards the unconditional
field, and ``w < 0`` extrapolates away from the condition (negative guidance; outside the paper's range, kept
for such experiments). NaN and infinite weights are an error naming the value, since they make every sample NaN.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import math

import torch
from torch import Tensor

from gf.guidance.parts import PartGuidance, parse_part_guidance
from gf.labels import exact_number

__all__ = [
    "GuidanceSchedule",
    "ConstantGuidance",
    "IntervalGuidance",
    "LinearGuidance",
    "parse_guidance",
    "guidance_label",
    "weight_at",
]


_TOL = 1e-6


def _finite(value: float, what: str) -> float:
    """``value`` as a float; a ``ValueError`` naming ``what`` when it is NaN or infinite."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number (w = 1: unguided; w > 1: guided), got {value}")
    return value


class GuidanceSchedule(ABC):
    """A guidance weight ``w(t)`` on flow time ``t`` in [0, 1] (``w = 1``: unguided)."""

    @abstractmethod
    def weight(self, t: float) -> float:
        """``w(t)`` for one time."""

    @property
    @abstractmethod
    def spec(self) -> str:
        """The string that :func:`parse_guidance` turns back into this schedule."""

    def __str__(self) -> str:
        return self.spec


@dataclass(frozen=True)
class ConstantGuidance(GuidanceSchedule):
    """``w(t) = w`` (the paper's guidance)."""

    w: float

    def __post_init__(self) -> None:
        _finite(self.w, "guidance weight w")

    def weight(self, t: float) -> float:
        return float(self.w)

    @property
    def spec(self) -> str:
        return exact_number(self.w)


@dataclass(frozen=True)
class IntervalGuidance(GuidanceSchedule):
    """``w(t) = w`` for ``t_lo <= t <= t_hi``, else ``1`` (unguided).

    The ends are inclusive up to ``1e-6``, so a float32 grid time such as ``0.8000000119`` counts as ``0.8``.
    """

    w: float
    t_lo: float
    t_hi: float

    def __post_init__(self) -> None:
        _finite(self.w, "interval guidance weight w")
        if not 0.0 <= self.t_lo <= self.t_hi <= 1.0:
            raise ValueError(f"interval guidance needs 0 <= t_lo <= t_hi <= 1, got t_lo={self.t_lo}, t_hi={self.t_hi}")

    def weight(self, t: float) -> float:
        return float(self.w) if self.t_lo - _TOL <= t <= self.t_hi + _TOL else 1.0

    @property
    def spec(self) -> str:
        return f"interval:{exact_number(self.w)}:{exact_number(self.t_lo)}:{exact_number(self.t_hi)}"


@dataclass(frozen=True)
class LinearGuidance(GuidanceSchedule):
    """``w(t)`` linear from ``w_start`` at ``t_start`` to ``w_end`` at ``t_end``, constant outside."""

    w_start: float
    w_end: float
    t_start: float = 0.0
    t_end: float = 1.0

    def __post_init__(self) -> None:
        _finite(self.w_start, "linear guidance w_start")
        _finite(self.w_end, "linear guidance w_end")
        if not 0.0 <= self.t_start < self.t_end <= 1.0:
            raise ValueError(f"linear guidance needs 0 <= t_start < t_end <= 1, got {self.t_start}, {self.t_end}")

    def weight(self, t: float) -> float:
        r = min(max((t - self.t_start) / (self.t_end - self.t_start), 0.0), 1.0)
        return float(self.w_start + (self.w_end - self.w_start) * r)

    @property
    def spec(self) -> str:
        tail = "" if (self.t_start, self.t_end) == (0.0, 1.0) else f":{exact_number(self.t_start)}:{exact_number(self.t_end)}"
        return f"linear:{exact_number(self.w_start)}:{exact_number(self.w_end)}{tail}"


_KINDS = {"interval": (IntervalGuidance, (3,)), "linear": (LinearGuidance, (2, 4)), "constant": (ConstantGuidance, (1,))}


def parse_guidance(spec: "str | float | int | Tensor | GuidanceSchedule"):
    """A guidance given as a number, a per-sample tensor, a schedule, or a spec string (see the module doc).

    Numbers and ``"2.0"`` come back as a ``float``; ``"parts:..."`` as a :class:`gf.guidance.parts.PartGuidance`;
    other strings as a :class:`GuidanceSchedule`. A NaN or
    infinite weight is a ``ValueError`` (any finite weight is accepted; see the module doc).
    """
    if isinstance(spec, (GuidanceSchedule, PartGuidance)):
        return spec
    if isinstance(spec, Tensor):
        if spec.is_floating_point() and not bool(torch.isfinite(spec).all()):
            raise ValueError("per-sample guidance weights must be finite, got a tensor with NaN or inf entries")
        return spec
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        return _finite(spec, "guidance weight w")
    if not isinstance(spec, str):
        raise TypeError(f"guidance must be a number, a tensor, a GuidanceSchedule or a spec string, got {spec!r}")
    text = spec.strip()
    try:
        value = float(text)
    except ValueError:
        pass
    else:
        return _finite(value, f"guidance weight {spec!r}")
    kind, *fields = text.split(":")
    if kind == "parts":  # one weight per condition part (gf.guidance.parts)
        return parse_part_guidance(fields, text)
    if kind not in _KINDS:
        raise ValueError(
            f"guidance {spec!r}: expected a number or one of 'interval:W:T_LO:T_HI', 'linear:W_START:W_END"
            "[:T_START:T_END]', 'parts:PART=W[:PART=W...]'"
        )
    cls, arities = _KINDS[kind]
    if len(fields) not in arities:
        raise ValueError(f"guidance {spec!r}: {kind} takes {' or '.join(map(str, arities))} numbers, got {len(fields)}")
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise ValueError(f"guidance {spec!r}: every field after {kind!r} must be a number") from None
    schedule = cls(*values)
    return float(schedule.w) if isinstance(schedule, ConstantGuidance) else schedule


def guidance_label(guidance) -> "float | str":
    """A number for a constant weight, the spec string for a schedule (for tables, file names and keys). Exact: every
    number is written as the shortest string that reads back to the same float, so two different schedules never
    share a label and :func:`parse_guidance` of a label gives its schedule back."""
    if isinstance(guidance, ConstantGuidance):
        return float(guidance.w)
    if isinstance(guidance, GuidanceSchedule):
        return guidance.spec
    if isinstance(guidance, PartGuidance):
        return guidance.spec
    if isinstance(guidance, Tensor) and guidance.ndim > 0:
        return "per-sample"
    return float(guidance)


def weight_at(guidance, t: "Tensor | float"):
    """The weight to use at time ``t``: a float (or the per-sample tensor given) for :func:`guided_velocity`.

    A schedule is evaluated at ``t`` on the host (for a scalar ``t``, or a ``(B,)`` ``t`` whose entries are
    equal, the solvers' case; otherwise per sample). On an accelerator that reads ``t`` back once per
    evaluation, which constant weights never do.
    """
    if not isinstance(guidance, GuidanceSchedule):
        return guidance
    t = torch.as_tensor(t)
    if t.ndim == 0 or t.numel() == 1:
        return guidance.weight(float(t))
    values = t.detach().cpu().tolist()
    if all(v == values[0] for v in values):
        return guidance.weight(values[0])
    return torch.tensor([guidance.weight(v) for v in values], dtype=t.dtype, device=t.device)
