"""Exact labels of numbers in spec strings (guidance schedules, time grids, training-time distributions)."""

from __future__ import annotations

__all__ = ["exact_number"]


def exact_number(value: float) -> str:
    """``value`` as the shortest string that ``float()`` reads back to the same float (``repr``, without a trailing
    ``.0``: ``2.0`` -> ``"2"``, ``0.1`` -> ``"0.1"``, ``1/3`` -> ``"0.3333333333333333"``), so two different
    settings never share a label. ``-0.0`` is written ``"0"``."""
    text = repr(float(value) + 0.0)
    return text[:-2] if text.endswith(".0") else text
