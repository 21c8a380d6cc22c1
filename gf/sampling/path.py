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
  ``norm`` (:mod:`gf.sampling.sde`). The last step is deterministic (:data:`gf.sampling.sde.SDE_LAST_STEPS`): ``mean`` (the drift without noise, SiT's
  default), ``euler`` (the ODE's step) or ``tweedie`` (``x1_hat``).

``x1_hat`` may be clipped to ``[-clip_x1, clip_x1]`` (the model's ``denoiser``); ``known`` coordinates are held at
their values before the first step and after every step. The NFE of a solve is the number of denoiser calls:
exactly ``K``.

Each sampler is one registered class (:mod:`gf.sampling.base`) whose ``Options`` name the options it reads.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

from gf.paths import Scheduler, SchedulerOutput, expand_time
from gf.sampling import options as opt
from gf.sampling.base import Sampler, SamplerOptions, SamplingProblem, register_sampler
from gf.sampling.ode import Known, ODESolution
from gf.sampling.sde import SDE_DIFFUSIONS

__all__ = ["Denoised", "PathSampler", "Ancestral", "DDIM", "EulerMaruyama", "sample_path"]


@dataclass
class Denoised:
    """The guided predictions at ``(t, x)``: the data ``x1`` and the noise ``eps`` (``x = alpha x1 + sigma eps``)."""

    x1: Tensor
    eps: Tensor


Denoiser = Callable[[Tensor, Tensor], Denoised]


class PathSampler(Sampler):
    """A sampler stepping ``x_t -> x_s`` (``t < s``) with the predictions at ``(t, x_t)`` on the model's path: one
    NFE per step, on the problem's time grid (:meth:`step`; ``last`` marks the final step)."""

    kind = "path"
    stages = 1

    def step(self, d: Denoised, x: Tensor, ct: SchedulerOutput, cs: SchedulerOutput, h: Tensor, last: bool,
             noise: Callable[[], Tensor]) -> Tensor:
        raise NotImplementedError

    def sample(self, problem: SamplingProblem) -> ODESolution:
        grid = problem.time_grid(getattr(self.options, "time_grid", "uniform"))
        return sample_path(self, problem.denoiser(self.options), problem.scheduler, problem.x0, grid,
                           known=Known.of(problem.known, problem.x0), generator=problem.generator,
                           return_trajectory=problem.return_trajectory)


@dataclass(frozen=True)
class AncestralOptions(SamplerOptions):
    temperature: float = opt.TEMPERATURE()
    clip_x1: float | None = opt.CLIP_X1()
    time_grid: str = opt.TIME_GRID()


@register_sampler
class Ancestral(PathSampler):
    """A draw of the posterior ``q(x_s | x_t, x1_hat)`` with its noise scaled by ``temperature`` (module docstring)."""

    name, aliases = "ancestral", ("ddpm",)
    description = "a draw of the path's posterior q(x_s | x_t, x1_hat): DDPM's step on any Gaussian path"
    Options = AncestralOptions

    @classmethod
    def stochastic(cls, options) -> bool:
        return options.temperature > 0

    def step(self, d, x, ct, cs, h, last, noise):
        a = ct.alpha_t / torch.where(cs.alpha_t > 0, cs.alpha_t, torch.ones_like(cs.alpha_t))
        var = torch.clamp(ct.sigma_t**2 - a**2 * cs.sigma_t**2, min=0.0)
        st2 = ct.sigma_t**2
        mean = (a * cs.sigma_t**2 / st2) * x + (cs.alpha_t * var / st2) * d.x1
        temperature = self.options.temperature
        if last or temperature == 0:
            return mean
        std = torch.sqrt(torch.clamp(var * cs.sigma_t**2 / st2, min=0.0))
        return mean + (temperature * std) * noise()


@dataclass(frozen=True)
class DDIMOptions(SamplerOptions):
    clip_x1: float | None = opt.CLIP_X1()
    ddim_eps: str = opt.DDIM_EPS()
    time_grid: str = opt.TIME_GRID()


@register_sampler
class DDIM(PathSampler):
    """``x_s = alpha_s x1_hat + sigma_s eps_hat`` (deterministic)."""

    name = "ddim"
    description = "x_s = alpha_s x1_hat + sigma_s eps_hat (deterministic; Euler on FM-OT without clipping)"
    Options = DDIMOptions

    def step(self, d, x, ct, cs, h, last, noise):
        return cs.alpha_t * d.x1 + cs.sigma_t * d.eps


@dataclass(frozen=True)
class SDEOptions(SamplerOptions):
    temperature: float = opt.TEMPERATURE()
    clip_x1: float | None = opt.CLIP_X1()
    ddim_eps: str = opt.DDIM_EPS()
    sde_diffusion: str = opt.SDE_DIFFUSION()
    sde_norm: float = opt.SDE_NORM()
    sde_last_step: str = opt.SDE_LAST_STEP()
    time_grid: str = opt.TIME_GRID()


@register_sampler
class EulerMaruyama(PathSampler):
    """An Euler-Maruyama step of ``dx = [u + w score] dt + T sqrt(2 w) dW``; the last step is ``sde_last_step``."""

    name = "sde"
    description = "Euler-Maruyama on the SDE with the flow's marginals (SiT): dx = [u + w score] dt + T sqrt(2w) dW"
    Options = SDEOptions

    def __init__(self, options=None, /, **values) -> None:
        super().__init__(options, **values)
        self.diffusion = SDE_DIFFUSIONS[self.options.sde_diffusion](self.options.sde_norm)

    @classmethod
    def stochastic(cls, options) -> bool:
        return options.temperature > 0

    def step(self, d, x, ct, cs, h, last, noise):
        u = ct.d_alpha_t * d.x1 + ct.d_sigma_t * d.eps
        last_step, temperature = self.options.sde_last_step, self.options.temperature
        if last and last_step == "tweedie":
            return d.x1
        if last and last_step == "euler":
            return x + h * u
        w = self.diffusion(ct)
        safe_sigma = torch.where(ct.sigma_t > 0, ct.sigma_t, torch.ones_like(ct.sigma_t))
        score_term = torch.where(ct.sigma_t > 0, w / safe_sigma, torch.zeros_like(w)) * d.eps  # w * score
        mean = x + h * (u - score_term)
        if last or temperature == 0:
            return mean
        return mean + (temperature * torch.sqrt(2 * w * h)) * noise()


class _CountingDenoiser:
    def __init__(self, fn: Denoiser) -> None:
        self.fn, self.nfe = fn, 0

    def __call__(self, t: Tensor, x: Tensor) -> Denoised:
        self.nfe += 1
        return self.fn(t, x)


def sample_path(
    step: PathSampler,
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
    from ``generator`` (on ``x``'s device), in the order of the steps. Returns an :class:`gf.sampling.ode.ODESolution`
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
