"""Samplers on a Gaussian path that step with the predicted data and noise: posterior steps and the reverse SDE.

Every Gaussian-path model (a flow on FM-OT, FM-CS or VP, or a DDPM baseline) gives, at ``(t, x)``, the guided
prediction of the data and of the noise, ``x1_hat`` and ``eps_hat``: a flow converts its guided velocity
``u~ = (1 - w) u(x) + w u(x | y)`` with Lemma 1 (``lem:vf_score``; :meth:`gf.paths.AffineGaussianPath.velocity_to_x1`,
``velocity_to_epsilon``), a DDPM from its eps or v output. On a grid ``0 = t_0 < ... < t_K = 1`` of ``K`` steps
(one evaluation of the guided field, one NFE, each) these samplers step from ``t = t_i`` to ``s = t_{i+1}``:

* ``ancestral`` (alias ``ddpm``): a draw of the path's posterior ``q(x_s | x_t, x1 = x1_hat)``, the DDPM step
  written for any Gaussian path ``x_t = alpha_t x1 + sigma_t x0``. The forward transition from the less noisy
  ``s`` to ``t`` is ``x_t | x_s ~ N(a x_s, v)`` with ``a = alpha_t / alpha_s`` and ``v = sigma_t^2 - a^2
  sigma_s^2``; its posterior has ::

      mean = a sigma_s^2 / sigma_t^2 x_t + alpha_s v / sigma_t^2 x1_hat,   std = sqrt(v sigma_s^2 / sigma_t^2),

  and the step is ``x_s = mean + T std z`` (``T = temperature`` scales the injected noise: Decision Diffuser's
  low-temperature sampling; ``T = 1`` is DDPM). On FM-OT at ``t = 0`` (``alpha_0 = 0``) the step forgets ``x_t``:
  ``x_s = alpha_s x1_hat + T sigma_s z``.
* ``ddim``: the deterministic step ``x_s = alpha_s x1_hat + sigma_s eps_hat`` (Song et al. 2021; on FM-OT without
  clipping it is an Euler step of the flow).
* ``sde``: Euler-Maruyama on the SDE with the flow's marginals (SiT, Ma et al. 2024)::

      dx = [u~(t, x) + w(t) score(t, x)] dt + T sqrt(2 w(t)) dW,   score = -eps_hat / sigma_t,

  (for ``T = 1`` and any ``w(t) >= 0`` the marginals are the ODE's: the Fokker-Planck terms of the score drift
  and of the noise cancel). ``u~`` is taken as ``d_alpha_t x1_hat + d_sigma_t eps_hat``, exact for the guided
  field. The diffusion coefficient ``w(t)`` (:data:`SDE_DIFFUSIONS`): ``sigma`` = ``norm sigma_t`` (SiT's
  default), ``sbdm`` = ``norm (sigma_t^2 d_alpha_t / alpha_t - sigma_t d_sigma_t)`` (the coefficient of DDPM's
  reverse SDE, Lemma 1's ``b_t``; 0 where ``alpha_t = 0``, at FM-OT's and FM-CS's ``t = 0``), ``constant`` =
  ``norm``. The last step is deterministic (:data:`SDE_LAST_STEPS`): ``mean`` (the drift without noise, SiT's
  default), ``euler`` (the ODE's step) or ``tweedie`` (``x1_hat``).

``x1_hat`` may be clipped to ``[-clip_x1, clip_x1]`` (the model's ``denoiser``); ``known`` coordinates are held at
their values before the first step and after every step. The NFE of a solve is the number of denoiser calls:
exactly ``K``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from gf.paths import Scheduler, SchedulerOutput, expand_time
from gf.solvers import ADAPTIVE_METHODS, FIXED_STEP_SOLVERS, METHODS, Known, ODESolution

__all__ = [
    "Denoised",
    "PathStep",
    "Ancestral",
    "DDIM",
    "EulerMaruyama",
    "SDEDiffusion",
    "SigmaDiffusion",
    "SBDMDiffusion",
    "ConstantDiffusion",
    "SDE_DIFFUSIONS",
    "SDE_LAST_STEPS",
    "STOCHASTIC_METHODS",
    "SOLVERS",
    "stages_of",
    "check_solver",
    "path_step",
    "sample_path",
]

#: samplers that step with ``(x1_hat, eps_hat)`` on the model's path (every Gaussian-path module has them)
STOCHASTIC_METHODS: tuple[str, ...] = ("ancestral", "ddpm", "ddim", "sde")
#: every sampler name a module's ``sample`` takes
SOLVERS: tuple[str, ...] = METHODS + STOCHASTIC_METHODS
SDE_LAST_STEPS: tuple[str, ...] = ("mean", "euler", "tweedie")


def stages_of(solver: str) -> int | None:
    """Evaluations of the guided field per step: 1, 2 or 4 for the fixed-step ODE methods, 1 for the path samplers,
    ``None`` for adaptive methods (they choose their own steps)."""
    if solver in FIXED_STEP_SOLVERS:
        return FIXED_STEP_SOLVERS[solver].stages
    if solver in STOCHASTIC_METHODS:
        return 1
    if solver in ADAPTIVE_METHODS:
        return None
    raise ValueError(f"unknown solver {solver!r}; known solvers: {', '.join(SOLVERS)}")


def check_solver(solver: str) -> str:
    """``solver`` when it is one of :data:`SOLVERS`, else a ``ValueError`` listing them."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; known solvers: {', '.join(SOLVERS)}")
    return solver


@dataclass
class Denoised:
    """The guided predictions at ``(t, x)``: the data ``x1`` and the noise ``eps`` (``x = alpha x1 + sigma eps``)."""

    x1: Tensor
    eps: Tensor


Denoiser = Callable[[Tensor, Tensor], Denoised]


# --- the SDE's diffusion coefficient -------------------------------------------------------------------------------

class SDEDiffusion(ABC):
    """A diffusion coefficient ``w(t) >= 0`` of the sampling SDE (the noise is ``sqrt(2 w) dW``), scaled by ``norm``."""

    name: str

    def __init__(self, norm: float = 1.0) -> None:
        if not (math.isfinite(norm) and norm >= 0):
            raise ValueError(f"the SDE's diffusion norm must be a finite number >= 0, got {norm}")
        self.norm = float(norm)

    @abstractmethod
    def __call__(self, c: SchedulerOutput) -> Tensor:
        ...


class SigmaDiffusion(SDEDiffusion):
    """``w(t) = norm * sigma_t``: SiT's default; no noise at the data end."""

    name = "sigma"

    def __call__(self, c: SchedulerOutput) -> Tensor:
        return self.norm * c.sigma_t


class SBDMDiffusion(SDEDiffusion):
    """``w(t) = norm * (sigma_t^2 d_alpha_t / alpha_t - sigma_t d_sigma_t)``: DDPM's reverse SDE (``norm = 1``);
    0 where ``alpha_t = 0`` (FM-OT's and FM-CS's ``t = 0``, where it would be infinite)."""

    name = "sbdm"

    def __call__(self, c: SchedulerOutput) -> Tensor:
        safe = torch.where(c.alpha_t > 0, c.alpha_t, torch.ones_like(c.alpha_t))
        # sigma d_sigma is 0 * inf at VP's t = 1 (where no step evaluates it): taken as 0 there
        ss = torch.where(c.sigma_t > 0, c.sigma_t * c.d_sigma_t, torch.zeros_like(c.sigma_t))
        w = c.sigma_t**2 * c.d_alpha_t / safe - ss
        return self.norm * torch.where(c.alpha_t > 0, w, torch.zeros_like(w))


class ConstantDiffusion(SDEDiffusion):
    """``w(t) = norm``."""

    name = "constant"

    def __call__(self, c: SchedulerOutput) -> Tensor:
        return torch.full_like(c.sigma_t, self.norm)


SDE_DIFFUSIONS: dict[str, type[SDEDiffusion]] = {cls.name: cls for cls in (SigmaDiffusion, SBDMDiffusion, ConstantDiffusion)}


# --- one step from t to s ----------------------------------------------------------------------------------------

class PathStep(ABC):
    """One step ``x_t -> x_s`` (``t < s``) from the predictions ``d`` at ``(t, x_t)``; ``last`` marks the final one."""

    name: str
    stochastic: bool = True

    @abstractmethod
    def step(self, d: Denoised, x: Tensor, ct: SchedulerOutput, cs: SchedulerOutput, h: Tensor, last: bool,
             noise: Callable[[], Tensor]) -> Tensor:
        ...


class Ancestral(PathStep):
    """A draw of the posterior ``q(x_s | x_t, x1_hat)`` with its noise scaled by ``temperature`` (module docstring)."""

    name = "ancestral"

    def __init__(self, temperature: float = 1.0) -> None:
        if not temperature >= 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        self.temperature = float(temperature)

    def step(self, d, x, ct, cs, h, last, noise):
        a = ct.alpha_t / torch.where(cs.alpha_t > 0, cs.alpha_t, torch.ones_like(cs.alpha_t))
        var = torch.clamp(ct.sigma_t**2 - a**2 * cs.sigma_t**2, min=0.0)
        st2 = ct.sigma_t**2
        mean = (a * cs.sigma_t**2 / st2) * x + (cs.alpha_t * var / st2) * d.x1
        if last or self.temperature == 0:
            return mean
        std = torch.sqrt(torch.clamp(var * cs.sigma_t**2 / st2, min=0.0))
        return mean + (self.temperature * std) * noise()


class DDIM(PathStep):
    """``x_s = alpha_s x1_hat + sigma_s eps_hat`` (deterministic)."""

    name, stochastic = "ddim", False

    def step(self, d, x, ct, cs, h, last, noise):
        return cs.alpha_t * d.x1 + cs.sigma_t * d.eps


class EulerMaruyama(PathStep):
    """An Euler-Maruyama step of ``dx = [u + w score] dt + T sqrt(2 w) dW``; the last step is ``last_step``."""

    name = "sde"

    def __init__(self, diffusion: SDEDiffusion, temperature: float = 1.0, last_step: str = "mean") -> None:
        if not temperature >= 0:
            raise ValueError(f"temperature must be >= 0, got {temperature}")
        if last_step not in SDE_LAST_STEPS:
            raise ValueError(f"unknown SDE last step {last_step!r}; choose one of {', '.join(SDE_LAST_STEPS)}")
        self.diffusion, self.temperature, self.last_step = diffusion, float(temperature), last_step

    def step(self, d, x, ct, cs, h, last, noise):
        u = ct.d_alpha_t * d.x1 + ct.d_sigma_t * d.eps
        if last and self.last_step == "tweedie":
            return d.x1
        if last and self.last_step == "euler":
            return x + h * u
        w = self.diffusion(ct)
        safe_sigma = torch.where(ct.sigma_t > 0, ct.sigma_t, torch.ones_like(ct.sigma_t))
        score_term = torch.where(ct.sigma_t > 0, w / safe_sigma, torch.zeros_like(w)) * d.eps  # w * score
        mean = x + h * (u - score_term)
        if last or self.temperature == 0:
            return mean
        return mean + (self.temperature * torch.sqrt(2 * w * h)) * noise()


def path_step(solver: str, temperature: float = 1.0, sde_diffusion: str = "sigma", sde_norm: float = 1.0,
              sde_last_step: str = "mean") -> PathStep:
    """The :class:`PathStep` of a sampler name of :data:`STOCHASTIC_METHODS`."""
    if solver in ("ancestral", "ddpm"):
        return Ancestral(temperature)
    if solver == "ddim":
        return DDIM()
    if solver == "sde":
        if sde_diffusion not in SDE_DIFFUSIONS:
            raise ValueError(f"unknown SDE diffusion {sde_diffusion!r}; choose one of {', '.join(SDE_DIFFUSIONS)}")
        return EulerMaruyama(SDE_DIFFUSIONS[sde_diffusion](sde_norm), temperature, sde_last_step)
    raise ValueError(f"{solver!r} is not a path sampler; choose one of {', '.join(STOCHASTIC_METHODS)}")


class _CountingDenoiser:
    def __init__(self, fn: Denoiser) -> None:
        self.fn, self.nfe = fn, 0

    def __call__(self, t: Tensor, x: Tensor) -> Denoised:
        self.nfe += 1
        return self.fn(t, x)


def sample_path(
    step: PathStep,
    denoise: Denoiser,
    scheduler: Scheduler,
    x: Tensor,
    grid: Tensor,
    known: Known | None = None,
    generator: torch.Generator | None = None,
    return_trajectory: bool = False,
) -> ODESolution:
    """Run ``step`` over ``grid`` (ascending flow times ``t_0 < ... < t_K``) from ``x`` at ``t_0``.

    ``denoise(t, x)`` returns the guided :class:`Denoised` predictions (one NFE per call). Injected noise is drawn
    from ``generator`` (on ``x``'s device), in the order of the steps. Returns an :class:`gf.solvers.ODESolution`
    whose ``nfe`` is the number of denoiser calls (``K``).
    """
    if grid.ndim != 1 or grid.numel() < 2 or not bool((grid[1:] > grid[:-1]).all()):
        raise ValueError("the grid of a path sampler must be a strictly increasing 1-D sequence of >= 2 flow times")
    field = _CountingDenoiser(denoise)
    if known is not None:
        x = known.apply(x)
    states = [x] if return_trajectory else None

    def noise() -> Tensor:
        return torch.randn(x.shape, dtype=x.dtype, device=x.device, generator=generator)

    steps = grid.numel() - 1
    hs = grid[1:] - grid[:-1]
    for i in range(steps):
        t, s = grid[i], grid[i + 1]
        ct, cs = scheduler(expand_time(t, x)), scheduler(expand_time(s, x))
        d = field(t, x)
        x = step.step(d, x, ct, cs, hs[i], i == steps - 1, noise)
        if known is not None:
            x = known.apply(x)
        if states is not None:
            states.append(x)
    traj = torch.stack(states) if states is not None else None
    return ODESolution(x=x, nfe=field.nfe, t=grid if return_trajectory else None, trajectory=traj)
