"""Parsers of option values, shared by the ``gf`` command and task plugins, and an argparse parser whose
errors are one line.

The value parsers raise :class:`argparse.ArgumentTypeError`, so argparse reports the option name and the bad value.
"""

from __future__ import annotations

import argparse

from gf.guidance.schedules import parse_guidance

__all__ = ["OneLineArgumentParser", "positive_int", "float_list", "int_list", "positive_int_list", "solver_name",
           "solver_list", "str_list", "guidance_value", "guidance_list"]


class OneLineArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line, ``PROG: error: MESSAGE (PROG --help lists the options)``,
    with exit status 2 (argparse's usage block is left out; ``--help`` prints it)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message}  ({self.prog} --help lists the options)\n")


def positive_int(text: str) -> int:
    """``"10"`` -> ``10``; an integer >= 1 (a step count, a sample count, a batch size)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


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


def positive_int_list(text: str) -> list[int]:
    """``"10,20"`` -> ``[10, 20]``, each >= 1 (step counts, NFE budgets)."""
    values = int_list(text)
    bad = [v for v in values if v < 1]
    if bad or not values:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers >= 1, got {text!r}")
    return values


def solver_name(text: str) -> str:
    """A registered sampler name (:func:`gf.sampling.sampler_names`: the ODE methods and the path samplers)."""
    from gf.sampling import sampler_names

    text = text.strip()
    if text not in sampler_names():
        raise argparse.ArgumentTypeError(f"unknown solver {text!r}; known solvers: {', '.join(sampler_names())}")
    return text


def solver_list(text: str) -> list[str]:
    """``"euler,sde"`` -> ``["euler", "sde"]``, each a known sampler (:func:`solver_name`)."""
    names = [solver_name(v) for v in text.split(",") if v.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated solver names, got {text!r}")
    return names


def str_list(text: str) -> list[str]:
    """``"a, b"`` -> ``["a", "b"]``."""
    return [v.strip() for v in text.split(",") if v.strip()]


def guidance_value(text: str):
    """One guidance weight or schedule: ``"2"`` -> ``2.0``, ``"interval:2.0:0.2:0.8"`` -> ``IntervalGuidance``."""
    try:
        return parse_guidance(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def guidance_list(text: str) -> list:
    """Guidance weights and schedules: ``"1,2,interval:2.0:0.2:0.8"`` -> ``[1.0, 2.0, IntervalGuidance(...)]``."""
    try:
        return [parse_guidance(v) for v in str_list(text)]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
