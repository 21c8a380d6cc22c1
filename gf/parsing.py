"""Parsers of comma-separated option values, shared by the ``gf`` command and task plugins.

They raise :class:`argparse.ArgumentTypeError`, so argparse reports the option name and the bad value.
"""

from __future__ import annotations

import argparse

from gf.schedules import parse_guidance

__all__ = ["float_list", "int_list", "str_list", "guidance_list"]


def float_list(text: str) -> list[float]:
    """``"1,1.5,2"`` -> ``[1.0, 1.5, 2.0]``."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def int_list(text: str) -> list[int]:
    """``"10,20"`` -> ``[10, 20]``."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def str_list(text: str) -> list[str]:
    """``"a, b"`` -> ``["a", "b"]``."""
    return [v.strip() for v in text.split(",") if v.strip()]


def guidance_list(text: str) -> list:
    """Guidance weights and schedules: ``"1,2,interval:2.0:0.2:0.8"`` -> ``[1.0, 2.0, IntervalGuidance(...)]``."""
    try:
        return [parse_guidance(v) for v in str_list(text)]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
