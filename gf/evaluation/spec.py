"""``SampleSpec``: how to sample, passed per call, and the one rule that turns an NFE budget into steps.

A spec is a frozen dataclass: the sampler (``solver`` and its ``steps``), the guidance weight or schedule (``w = 1``
is unguided; the paper's ``(1 - w) u(x) + w u(x | y)``), the evaluation's base ``seed`` (:mod:`gf.seeds`), the
network's ``precision``, the starting-noise std ``noise_std`` (the paper's nu), and the options of the path
samplers (:mod:`gf.stochastic`): ``temperature`` (injected-noise scale of ``ancestral``/``ddpm``/``sde``),
``clip_x1`` and ``ddim_eps`` (clipping of the predicted data and the DDIM convention), and the SDE's diffusion
coefficient, its norm and its last step. Adaptive ODE methods read ``atol``/``rtol``; fixed-step solvers and the path
samplers read ``time_grid`` (``uniform``, the paper's, F5-TTS's ``sway:S`` or a DDPM's knots ``snr-cosine:T``:
:mod:`gf.time_grids`).

It travels to :meth:`gf.module.GuidedFlowModule.sample` with each call (``module.sample(cond, spec=spec)``);
nothing is set on a loaded module. A module's defaults -- its checkpoint's ``sample_*`` settings and, for a
DDPM, its ``temperature``, ``clip_x1`` and ``ddim_eps`` -- are :meth:`~gf.module.GuidedFlowModule.default_spec`;
an evaluation replaces the fields it sweeps (``spec.replace(solver="sde", temperature=0.5)``). A new sampler
option is one field here (and the sampler that reads it).

:meth:`SampleSpec.fields` is what a result row records and what its resume key hashes: the fields the solver
reads, the others ``None`` (a temperature means nothing to ``euler``), so two specs that sample alike have the
same fields.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

from gf.precision import check_precision
from gf.schedules import guidance_label, parse_guidance
from gf.solvers import ADAPTIVE_METHODS, FIXED_STEP_SOLVERS, check_steps
from gf.time_grids import time_grid_label
from gf.stochastic import SDE_DIFFUSIONS, SDE_LAST_STEPS, SOLVERS, STOCHASTIC_METHODS, check_solver, stages_of

__all__ = ["SampleSpec", "StepBudget", "steps_for_nfe", "noise_fields", "DDIM_EPS", "SOLVER_FIELDS"]

#: the two DDIM conventions (what eps a ``ddim`` step keeps when ``clip_x1`` clipped ``x1_hat``): diffusers', ADM's
DDIM_EPS = ("raw", "from_x1")

#: the option fields each sampler reads, beyond the common ones (solver, steps, guidance, seed, precision, noise_std)
SOLVER_FIELDS: dict[str, tuple[str, ...]] = {
    **{m: ("time_grid",) for m in FIXED_STEP_SOLVERS},
    **{m: ("atol", "rtol") for m in ADAPTIVE_METHODS},
    "ancestral": ("temperature", "clip_x1", "time_grid"),
    "ddpm": ("temperature", "clip_x1", "time_grid"),
    "ddim": ("clip_x1", "ddim_eps", "time_grid"),
    "sde": ("temperature", "clip_x1", "ddim_eps", "sde_diffusion", "sde_norm", "sde_last_step", "time_grid"),
}
_OPTIONS = ("temperature", "clip_x1", "ddim_eps", "sde_diffusion", "sde_norm", "sde_last_step", "atol", "rtol",
            "time_grid")


@dataclass(frozen=True)
class SampleSpec:
    """One way of sampling (module docstring). ``steps`` is ``None`` for adaptive methods.

    ``guidance`` is a weight, a schedule spec string such as ``"interval:2.0:0.2:0.8"`` or a
    :class:`gf.schedules.GuidanceSchedule` (:func:`gf.schedules.parse_guidance`).
    """

    solver: str = "euler"
    steps: int | None = 10
    guidance: Any = 1.0
    seed: int = 0
    precision: str = "32"
    noise_std: float = 1.0
    temperature: float = 1.0
    clip_x1: float | None = None
    ddim_eps: str = "from_x1"
    sde_diffusion: str = "sigma"
    sde_norm: float = 1.0
    sde_last_step: str = "mean"
    atol: float = 1e-5
    rtol: float = 1e-5
    time_grid: str = "uniform"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        check_solver(self.solver)
        if self.solver in ADAPTIVE_METHODS:
            set_(self, "steps", None)
        else:
            set_(self, "steps", check_steps(self.steps, f"steps of {self.solver!r}"))
        set_(self, "guidance", parse_guidance(self.guidance))
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        set_(self, "seed", int(self.seed))
        set_(self, "precision", check_precision(self.precision))
        for name in ("noise_std", "temperature", "sde_norm", "atol", "rtol"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0) or (name in ("noise_std", "atol", "rtol") and value == 0):
                need = "> 0" if name in ("noise_std", "atol", "rtol") else ">= 0"
                raise ValueError(f"{name} must be a finite number {need}, got {getattr(self, name)!r}")
            set_(self, name, value)
        if self.clip_x1 is not None:
            if not (math.isfinite(float(self.clip_x1)) and float(self.clip_x1) > 0):
                raise ValueError(f"clip_x1 must be a positive number or None (no clipping), got {self.clip_x1!r}")
            set_(self, "clip_x1", float(self.clip_x1))
        if self.ddim_eps not in DDIM_EPS:
            raise ValueError(f"ddim_eps must be 'raw' (diffusers) or 'from_x1' (ADM), got {self.ddim_eps!r}")
        if self.sde_diffusion not in SDE_DIFFUSIONS:
            raise ValueError(f"sde_diffusion must be one of {', '.join(SDE_DIFFUSIONS)}, got {self.sde_diffusion!r}")
        set_(self, "time_grid", time_grid_label(self.time_grid))
        if self.sde_last_step not in SDE_LAST_STEPS:
            raise ValueError(f"sde_last_step must be one of {', '.join(SDE_LAST_STEPS)}, got {self.sde_last_step!r}")

    def replace(self, **changes: Any) -> "SampleSpec":
        """A copy with ``changes`` (validated again)."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            raise TypeError(f"SampleSpec has no field(s) {unknown}")
        return dataclasses.replace(self, **changes)

    @property
    def stochastic(self) -> bool:
        """Whether the sampler injects noise along the way (beyond the starting noise)."""
        return self.solver in ("ancestral", "ddpm", "sde") and self.temperature > 0

    @property
    def is_path_sampler(self) -> bool:
        """Whether the solver steps with the predicted data and noise on the path (:mod:`gf.stochastic`)."""
        return self.solver in STOCHASTIC_METHODS

    @property
    def label(self) -> float | str:
        """The guidance as a number or a schedule's spec string."""
        return guidance_label(self.guidance)

    def fields(self) -> dict[str, Any]:
        """The row fields of this spec: the common ones and the options the solver reads (the others ``None``);
        ``time_grid`` only when it is not the uniform grid."""
        read = SOLVER_FIELDS[self.solver]
        out = {"solver": self.solver, "steps": self.steps, "guidance": self.label, "seed": self.seed,
               "precision": self.precision, "noise_std": self.noise_std}
        out.update({name: (getattr(self, name) if name in read else None) for name in _OPTIONS})
        if out["time_grid"] in (None, "uniform"):  # the paper's grid: absent, so rows and keys made before the
            del out["time_grid"]                   # field existed still match (--resume reuses them)
        return out

    def describe(self) -> str:
        """A short label for progress bars: ``sde 10 steps w=2 T=0.5``."""
        parts = [self.solver] + ([f"{self.steps} steps"] if self.steps is not None else [])
        parts.append(f"w={self.label}")
        for name, short in (("temperature", "T"), ("sde_diffusion", "w(t)"), ("clip_x1", "clip"),
                            ("time_grid", "grid")):
            value = self.fields().get(name)
            if value is not None:
                parts.append(f"{short}={value:g}" if isinstance(value, float) else f"{short}={value}")
        return " ".join(parts)


def noise_fields(specs, batch_size: int | None, device) -> dict[str, Any]:
    """The cell fields a stochastic sampler's results also depend on: its injected noise is drawn per batch (so the
    batch size matters) on the model's device (CPU and CUDA generators differ); ``{}`` when every spec is
    deterministic (their starting noise is the batch- and device-independent root stream)."""
    import torch

    if not any(getattr(s, "stochastic", False) for s in specs):
        return {}
    return {"batch_size": batch_size, "noise_device": torch.device(device).type}


@dataclass(frozen=True)
class StepBudget:
    """An NFE budget turned into steps: ``steps`` of ``solver`` use ``nfe`` evaluations; ``note`` says how the
    budget was rounded (``""`` when it was exact)."""

    solver: str
    budget: int
    steps: int
    nfe: int
    note: str = ""


def steps_for_nfe(nfe: int, solver: str) -> StepBudget:
    """The one rule from an NFE budget to steps: ``floor(nfe / stages)`` steps (at least 1), where ``stages`` is
    the solver's evaluations per step (euler 1, midpoint/heun 2, rk4 4, the path samplers 1).

    A budget that is not a multiple of the stages is rounded down (never above the budget), and ``note`` says so;
    a budget below one step is rounded up to one step, also with a note. Adaptive methods choose their own steps:
    asking them for an NFE budget is a ``ValueError``.
    """
    nfe = check_steps(nfe, "an NFE budget")
    if solver not in SOLVERS:
        check_solver(solver)
    stages = stages_of(solver)
    if stages is None:
        raise ValueError(f"{solver!r} is adaptive and chooses its own steps; an NFE budget needs a fixed-step solver "
                         f"({', '.join(FIXED_STEP_SOLVERS)}) or a path sampler ({', '.join(STOCHASTIC_METHODS)})")
    steps = max(1, nfe // stages)
    used = steps * stages
    note = ""
    if used != nfe:
        note = (f"NFE {nfe} is not a multiple of {solver}'s {stages} evaluations per step: {steps} step"
                f"{'s' if steps != 1 else ''} = NFE {used}")
    return StepBudget(solver=solver, budget=nfe, steps=steps, nfe=used, note=note)
