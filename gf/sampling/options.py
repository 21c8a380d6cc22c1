"""The sampler options that several samplers read, each declared once (:class:`gf.sampling.base.Option`).

The declaration order here is the order of the options in rows, specs, ``--help`` and of a sweep's product. A
sampler of its own with an option no other sampler reads may declare it in its ``Options`` with
:func:`gf.sampling.base.option`.
"""

from __future__ import annotations

from gf.sampling.base import Option
from gf.sampling.sde import SDE_DIFFUSIONS, SDE_LAST_STEPS
from gf.sampling.time_grids import GRID_SPECS, time_grid_label

__all__ = ["TEMPERATURE", "CLIP_X1", "DDIM_EPS", "SDE_DIFFUSION", "SDE_NORM", "SDE_LAST_STEP", "ATOL", "RTOL",
           "TIME_GRID"]


def _non_negative(value: float) -> float:
    if value < 0:
        raise ValueError(f"must be a finite number >= 0, got {value!r}")
    return value


def _positive(value: float) -> float:
    if value <= 0:
        raise ValueError(f"must be a positive number or 'none' (no clipping), got {value!r}")
    return value


TEMPERATURE = Option(
    float, 1.0, "scale T of the injected noise of ancestral/ddpm/sde (1: the exact sampler; < 1 sharpens; 0: the "
                "posterior mean / the drift); of meanflow_ancestral, in [0, 1], the share of fresh noise in each "
                "re-noising (1: all fresh; 0: the implied noise, deterministic)", check=_non_negative, sweep=True, short="T")
CLIP_X1 = Option(
    float, None, "clip the predicted data x1_hat to [-C, C] ('none': no clipping)", nullable=True, check=_positive,
    short="clip")
DDIM_EPS = Option(
    str, "from_x1", "with clip_x1, the eps a ddim/sde step keeps: raw (the net's, as diffusers) or from_x1 (re-derived "
                    "from the clipped x1_hat, as ADM)", choices=("raw", "from_x1"))
SDE_DIFFUSION = Option(
    str, "sigma", "diffusion coefficient w(t) of the sde sampler: sigma (norm sigma_t, SiT's), sbdm (DDPM's reverse "
                  "SDE), constant (norm)", choices=tuple(SDE_DIFFUSIONS), sweep=True, short="w(t)")
SDE_NORM = Option(float, 1.0, "scale of the sde's diffusion coefficient w(t)", check=_non_negative)
SDE_LAST_STEP = Option(
    str, "mean", "the sde's deterministic last step: mean (drift only, SiT's), euler (the ODE's) or tweedie (x1_hat)",
    choices=SDE_LAST_STEPS)


def _tolerance(value: float) -> float:
    if value <= 0:
        raise ValueError(f"must be a finite number > 0, got {value!r}")
    return value


ATOL = Option(float, 1e-5, "absolute tolerance of the adaptive ODE methods (torchdiffeq)", check=_tolerance)
RTOL = Option(float, 1e-5, "relative tolerance of the adaptive ODE methods (torchdiffeq)", check=_tolerance)
TIME_GRID = Option(
    str, "uniform", f"time grid of the steps: {GRID_SPECS}; gf.sampling.time_grids", check=time_grid_label,
    sweep=True, short="grid", omit_default=True)
