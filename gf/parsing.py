"""Parsers of option values, shared by the ``gf`` command and task plugins, and an argparse parser whose
errors are one line.

The value parsers raise :class:`argparse.ArgumentTypeError`, so argparse reports the option name and the bad value.
"""

from __future__ import annotations

import argparse

from gf.precision import SAMPLE_PRECISIONS
from gf.schedules import parse_guidance

__all__ = ["OneLineArgumentParser", "positive_int", "float_list", "int_list", "positive_int_list", "solver_name",
           "str_list", "guidance_value", "guidance_list", "clip_value", "add_precision_argument",
           "add_diffusion_sampling_arguments"]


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
    """A sampler name: one of :data:`gf.solvers.METHODS`, or ``ddpm``/``ddim`` (diffusion checkpoints)."""
    from gf.diffusion import DIFFUSION_SAMPLERS
    from gf.solvers import METHODS

    if text not in METHODS + DIFFUSION_SAMPLERS:
        raise argparse.ArgumentTypeError(
            f"unknown solver {text!r}; known solvers: {', '.join(METHODS)} (diffusion checkpoints also "
            f"{', '.join(DIFFUSION_SAMPLERS)})"
        )
    return text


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


def clip_value(text: str) -> float | str:
    """``--clip-x1``: a positive bound ``"5"`` -> ``5.0``, or ``"none"`` (no clipping)."""
    if text.strip().lower() == "none":
        return "none"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'none', got {text!r}")
    return value


def add_diffusion_sampling_arguments(parser: argparse.ArgumentParser) -> None:
    """``--ddim-eps raw|from_x1`` and ``--clip-x1 C|none``: a diffusion checkpoint's DDIM convention and clipping
    of the predicted data ``x1_hat``, applied with :func:`gf.diffusion.override_sampling`."""
    parser.add_argument("--ddim-eps", choices=("raw", "from_x1"), default=None,
                        help="diffusion checkpoints: the noise a ddim step keeps after clipping x1_hat (raw: the "
                             "net's, as diffusers; from_x1: re-derived from the clipped x1_hat, as ADM; default: "
                             "the checkpoint's ddim_eps)")
    parser.add_argument("--clip-x1", type=clip_value, default=None,
                        help="diffusion checkpoints: clip x1_hat to [-C, C] in ddpm/ddim steps, or 'none' for no "
                             "clipping (default: the checkpoint's clip_x1)")


def add_precision_argument(parser: argparse.ArgumentParser) -> None:
    """``--precision 32|bf16``: the network's forwards while sampling (:mod:`gf.precision`)."""
    parser.add_argument("--precision", choices=SAMPLE_PRECISIONS, default=None,
                        help="sampling precision: 32, or bf16 autocast for the network (the solver stays fp32); "
                             "default: the checkpoint's sample_precision")
