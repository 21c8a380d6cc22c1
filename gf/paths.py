"""Gaussian probability paths and their schedulers.

A *scheduler* is a pair of differentiable functions ``(alpha_t, sigma_t)`` on
``[0, 1]`` with ``alpha_0 = 0 = sigma_1`` and ``alpha_1 = 1 = sigma_0`` (the
paper's ``e:gaussian_cond_paths``). Time runs from ``t = 0`` (noise) to
``t = 1`` (data), the flow-matching convention used throughout ``gf``; diffusion
code that counts time the other way is converted at its boundary
(:mod:`gf.diffusion`).

The conditional path is ``p_t(x | x1) = N(x | alpha_t x1, sigma_t^2 I)`` and a
sample of it is ``x_t = alpha_t x1 + sigma_t x0`` with ``x0 ~ N(0, I)``; its
conditional velocity is ``dx_t = d_alpha_t x1 + d_sigma_t x0`` (``algo:training``).

:class:`AffineGaussianPath` also converts exactly between the three common
network parametrisations -- velocity ``u``, noise ``eps`` (= ``x0``), data
``x1`` and ``v = alpha x0 - sigma x1`` -- and the score, using Lemma 1 (``lem:vf_score``)::

    u_t(x) = a_t x + b_t * score_t(x),
    a_t = d_alpha_t / alpha_t,  b_t = (d_alpha_t sigma_t - alpha_t d_sigma_t) sigma_t / alpha_t,
    score_t(x) = -eps / sigma_t.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

__all__ = [
    "SchedulerOutput",
    "Scheduler",
    "CondOTScheduler",
    "CosineScheduler",
    "VPScheduler",
    "DiscreteScheduler",
    "CosineDiffusionScheduler",
    "LinearDiffusionScheduler",
    "time_at_log_snr",
    "cosine_alpha_bars",
    "linear_alpha_bars",
    "PathSample",
    "AffineGaussianPath",
    "expand_time",
]


def expand_time(t: Tensor | float, like: Tensor) -> Tensor:
    """Broadcast a scalar or per-sample time ``t`` (shape ``()`` or ``(B,)``) against ``like`` (``(B, ...)``)."""
    t = torch.as_tensor(t, dtype=like.dtype, device=like.device)
    if t.ndim == 0:
        return t
    if t.ndim != 1 or t.shape[0] != like.shape[0]:
        raise ValueError(f"time must be a scalar or have shape ({like.shape[0]},), got {tuple(t.shape)}")
    return t.reshape(-1, *([1] * (like.ndim - 1)))


@dataclass
class SchedulerOutput:
    """Values of a scheduler at time ``t``: ``alpha_t``, ``sigma_t`` and their time derivatives."""

    alpha_t: Tensor
    sigma_t: Tensor
    d_alpha_t: Tensor
    d_sigma_t: Tensor


class Scheduler(ABC):
    """A Gaussian-path scheduler ``(alpha_t, sigma_t)``; ``scheduler(t)`` returns a :class:`SchedulerOutput`.

    Subclasses implement :meth:`__call__` for tensors ``t`` of any shape; the output has the shape of ``t``.
    """

    @abstractmethod
    def __call__(self, t: Tensor) -> SchedulerOutput:
        ...

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class CondOTScheduler(Scheduler):
    """FM-OT (Lipman et al. 2022): ``alpha_t = t``, ``sigma_t = 1 - t``."""

    def __call__(self, t: Tensor) -> SchedulerOutput:
        return SchedulerOutput(alpha_t=t, sigma_t=1 - t, d_alpha_t=torch.ones_like(t), d_sigma_t=-torch.ones_like(t))


class CosineScheduler(Scheduler):
    """FM-CS (Albergo & Vanden-Eijnden 2022): ``alpha_t = sin(pi t / 2)``, ``sigma_t = cos(pi t / 2)``."""

    def __call__(self, t: Tensor) -> SchedulerOutput:
        half_pi = math.pi / 2
        return SchedulerOutput(
            alpha_t=torch.sin(half_pi * t),
            sigma_t=torch.cos(half_pi * t).clamp(min=0.0),  # cos(pi/2) is -4e-8 in float32
            d_alpha_t=half_pi * torch.cos(half_pi * t),
            d_sigma_t=-half_pi * torch.sin(half_pi * t),
        )


class VPScheduler(Scheduler):
    """The variance-preserving (DDPM) scheduler in flow time (t = 0 noise, t = 1 data).

    ``alpha_t = zeta(1 - t)``, ``sigma_t = sqrt(1 - zeta(1 - t)^2)`` with
    ``zeta(s) = exp(-s^2 (beta_max - beta_min) / 4 - s beta_min / 2)`` (Song et al. 2021's
    VP SDE, ``beta(s) = beta_min + s (beta_max - beta_min)``; the paper's appendix uses
    ``c1 = beta_max = 20``, ``c2 = beta_min = 0.1``).

    Note: the paper's appendix writes ``alpha_t = 1 - zeta(1 - t)``. That is a typo: it
    gives ``alpha_1 = 1 - zeta(0) = 0`` instead of ``alpha_1 = 1`` and breaks
    ``alpha_t^2 + sigma_t^2 = 1``. We use ``alpha_t = zeta(1 - t)``.

    ``alpha_0 = zeta(1) ~ 0.0066`` is only *near* zero: the VP path starts at
    ``N(0, sigma_0^2 I)`` with ``sigma_0 ~ 0.99998``, not at exactly ``N(0, I)``.
    ``d_sigma_t = -alpha_t d_alpha_t / sigma_t`` diverges at ``t = 1`` (it is ``-inf`` there).
    """

    def __init__(self, beta_min: float = 0.1, beta_max: float = 20.0) -> None:
        if not 0 <= beta_min <= beta_max:
            raise ValueError(f"VPScheduler needs 0 <= beta_min <= beta_max, got beta_min={beta_min}, beta_max={beta_max}")
        self.beta_min = float(beta_min)
        self.beta_max = float(beta_max)

    def log_zeta(self, s: Tensor) -> Tensor:
        return -0.25 * s**2 * (self.beta_max - self.beta_min) - 0.5 * s * self.beta_min

    def zeta(self, s: Tensor) -> Tensor:
        return torch.exp(self.log_zeta(s))

    def __call__(self, t: Tensor) -> SchedulerOutput:
        s = 1 - t
        log_alpha = self.log_zeta(s)
        alpha = torch.exp(log_alpha)
        # sigma = sqrt(1 - alpha^2) via expm1: no cancellation near t = 1, so sigma > 0 (and d_sigma finite)
        # for every float32 t < 1
        sigma = torch.sqrt(torch.clamp(-torch.expm1(2 * log_alpha), min=0.0))
        # d/dt zeta(1 - t) = zeta(1 - t) * ((1 - t) (beta_max - beta_min) / 2 + beta_min / 2)
        d_alpha = alpha * (0.5 * s * (self.beta_max - self.beta_min) + 0.5 * self.beta_min)
        d_sigma = -alpha * d_alpha / sigma
        return SchedulerOutput(alpha_t=alpha, sigma_t=sigma, d_alpha_t=d_alpha, d_sigma_t=d_sigma)

    def __repr__(self) -> str:
        return f"VPScheduler(beta_min={self.beta_min}, beta_max={self.beta_max})"


def time_at_log_snr(scheduler: Scheduler, log_snr: Tensor, iters: int = 60) -> Tensor:
    """The flow times ``t`` in ``[0, 1]`` where the path's ``log(alpha_t^2 / sigma_t^2)`` equals ``log_snr``, in float64
    (bisection, ``iters`` halvings; the signal-to-noise ratio of a Gaussian path grows with ``t``). A level below the
    path's SNR at ``t = 0`` gives 0, one above it at ``t = 1`` gives 1."""
    lo = torch.zeros_like(log_snr, dtype=torch.float64)
    hi = torch.ones_like(log_snr, dtype=torch.float64)
    for _ in range(iters):
        mid = (lo + hi) / 2
        c = scheduler(mid)
        value = 2 * (torch.log(c.alpha_t.clamp_min(1e-300)) - torch.log(c.sigma_t.clamp_min(1e-300)))
        below = value < log_snr
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return (lo + hi) / 2


def cosine_alpha_bars(num_timesteps: int, s: float = 0.008, max_beta: float = 0.999) -> Tensor:
    """Nichol & Dhariwal (2021)'s cosine schedule, as Decision Diffuser computes it (float64).

    ``f(u) = cos((u + s) / (1 + s) * pi / 2)^2`` on ``u = k / T``, ``k = 0..T``; ``beta_k = 1 - f((k+1)/T) / f(k/T)``
    clipped to ``[0, max_beta]``; ``alpha_bar_k = prod_{j <= k} (1 - beta_j)`` for ``k = 0..T-1``.
    Without the clip ``alpha_bar_{T-1}`` would be exactly 0; with it, ``alpha_bar_{T-1} = 0.001 alpha_bar_{T-2}``.
    """
    if num_timesteps < 1:
        raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")
    u = torch.arange(num_timesteps + 1, dtype=torch.float64) / num_timesteps
    f = torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2
    f = f / f[0]
    betas = (1 - f[1:] / f[:-1]).clamp(0.0, max_beta)
    return torch.cumprod(1 - betas, dim=0)


def linear_alpha_bars(num_timesteps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02) -> Tensor:
    """Ho et al. (2020)'s linear schedule: ``beta_k`` evenly spaced in ``[beta_start, beta_end]`` (float64)."""
    if num_timesteps < 1:
        raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")
    betas = torch.linspace(beta_start, beta_end, num_timesteps, dtype=torch.float64)
    return torch.cumprod(1 - betas, dim=0)


class DiscreteScheduler(Scheduler):
    """A discrete-time DDPM schedule of ``T`` steps, in flow time.

    Diffusion step ``k = 0..T-1`` (``k = 0`` the least noisy) with ``x_k = sqrt(alpha_bar_k) x1 +
    sqrt(1 - alpha_bar_k) eps`` sits at flow time ``t_k = 1 - (k + 1) / T``: ``t_{T-1} = 0`` is the noisiest step
    and ``t = 1`` is the data (``alpha_bar = 1``). So ``alpha_t = sqrt(alpha_bar)`` and ``sigma_t =
    sqrt(1 - alpha_bar)`` at the knots; between knots ``log alpha_bar`` is linear in ``t`` (only the probability-flow
    ODE solvers evaluate there).

    ``discrete = True`` tells :class:`gf.module.GuidedFlowModule` to train on the knots (``k ~ U{0..T-1}``, as
    DDPM does) and :class:`gf.diffusion.DiffusionModule` to sample on them: :meth:`grid` with ``K = T`` steps
    visits every step (ancestral DDPM exactly), with ``K < T`` the ``K`` evenly spaced steps of Nichol & Dhariwal's
    respacing, then ``t = 1``. Each step is one network evaluation.
    """

    discrete = True

    def __init__(self, alpha_bars: Sequence[float] | Tensor) -> None:
        ab = torch.as_tensor(alpha_bars, dtype=torch.float64).flatten()
        if ab.numel() < 1 or not bool(((ab > 0) & (ab < 1)).all()) or not bool((ab[1:] <= ab[:-1]).all()):
            raise ValueError("DiscreteScheduler needs alpha_bars in (0, 1), non-increasing in the diffusion step k")
        self.num_timesteps = int(ab.numel())
        t_knots = 1 - (torch.arange(self.num_timesteps, dtype=torch.float64) + 1) / self.num_timesteps
        # ascending flow time: knots k = T-1 .. 0, then the data at t = 1
        self._times = torch.cat([t_knots.flip(0), torch.ones(1, dtype=torch.float64)])
        self._log_ab = torch.cat([ab.log().flip(0), torch.zeros(1, dtype=torch.float64)])

    @property
    def alpha_bars(self) -> Tensor:
        """``alpha_bar_k`` for ``k = 0..T-1`` (float64)."""
        return self._log_ab[:-1].flip(0).exp()

    def timesteps(self) -> Tensor:
        """The flow times ``t_k`` of the diffusion steps ``k = 0..T-1`` (float64)."""
        return self._times[:-1].flip(0)

    def train_times(self, n: int, device=None, dtype=torch.float32, generator: torch.Generator | None = None) -> Tensor:
        """``n`` flow times ``t_k`` with ``k ~ U{0, ..., T-1}`` (DDPM's training distribution)."""
        k = torch.randint(0, self.num_timesteps, (n,), device=device, generator=generator)
        return (1 - (k.to(torch.float64) + 1) / self.num_timesteps).to(dtype)

    def grid(self, steps: int, device=None, dtype=torch.float32) -> Tensor:
        """The ascending sampling grid of ``steps`` diffusion steps (``steps + 1`` times ending at ``t = 1``)."""
        if not 1 <= int(steps) <= self.num_timesteps:
            raise ValueError(f"a {self.num_timesteps}-step discrete schedule samples with 1..{self.num_timesteps} "
                             f"steps, got {steps}")
        k = torch.linspace(self.num_timesteps - 1, 0, int(steps), dtype=torch.float64).round()
        t = 1 - (k + 1) / self.num_timesteps
        return torch.cat([t, torch.ones(1, dtype=torch.float64)]).to(device=device, dtype=dtype)

    def __call__(self, t: Tensor) -> SchedulerOutput:
        t = torch.as_tensor(t)
        times, log_ab = self._times.to(t.device), self._log_ab.to(t.device)
        tt = t.to(torch.float64).clamp(0.0, 1.0)
        i = torch.searchsorted(times, tt.reshape(-1), right=True).clamp(1, times.numel() - 1).reshape(tt.shape)
        t0, t1 = times[i - 1], times[i]
        slope = (log_ab[i] - log_ab[i - 1]) / (t1 - t0)
        la = torch.where(tt >= t1, log_ab[i], log_ab[i - 1] + slope * (tt - t0))  # exact at the knots
        alpha = torch.exp(0.5 * la)
        sigma = torch.sqrt(torch.clamp(-torch.expm1(la), min=0.0) + 0.0)  # + 0.0: no -0.0 at t = 1
        d_alpha = 0.5 * alpha * slope
        d_sigma = -alpha * d_alpha / sigma
        dtype = t.dtype if t.is_floating_point() else torch.get_default_dtype()
        return SchedulerOutput(alpha_t=alpha.to(dtype), sigma_t=sigma.to(dtype), d_alpha_t=d_alpha.to(dtype),
                               d_sigma_t=d_sigma.to(dtype))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_timesteps={self.num_timesteps})"


class CosineDiffusionScheduler(DiscreteScheduler):
    """Decision Diffuser's schedule: Nichol & Dhariwal's cosine ``alpha_bar`` (:func:`cosine_alpha_bars`), ``T`` steps.

    The paper's RL baseline uses ``num_timesteps = 200`` (``app:expr_details``).
    """

    def __init__(self, num_timesteps: int = 200, s: float = 0.008, max_beta: float = 0.999) -> None:
        self.s, self.max_beta = float(s), float(max_beta)
        super().__init__(cosine_alpha_bars(num_timesteps, s, max_beta))


class LinearDiffusionScheduler(DiscreteScheduler):
    """Ho et al.'s linear-beta DDPM schedule (diffusers' ``DDPMScheduler`` default), ``T`` steps."""

    def __init__(self, num_timesteps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02) -> None:
        self.beta_start, self.beta_end = float(beta_start), float(beta_end)
        super().__init__(linear_alpha_bars(num_timesteps, beta_start, beta_end))


@dataclass
class PathSample:
    """A sample of the conditional path: ``x_t = alpha_t x1 + sigma_t x0`` and its velocity ``dx_t``."""

    x0: Tensor
    x1: Tensor
    t: Tensor
    x_t: Tensor
    dx_t: Tensor


class AffineGaussianPath:
    """The Gaussian path ``x_t = alpha_t x1 + sigma_t x0`` of a :class:`Scheduler`.

    All methods take ``t`` as a scalar or a ``(B,)`` tensor and broadcast it against ``x``.
    """

    def __init__(self, scheduler: Scheduler) -> None:
        if not isinstance(scheduler, Scheduler):
            raise TypeError(f"AffineGaussianPath needs a gf.paths.Scheduler, got {type(scheduler).__name__}")
        self.scheduler = scheduler

    def coefficients(self, t: Tensor | float, like: Tensor) -> SchedulerOutput:
        return self.scheduler(expand_time(t, like))

    def sample(self, x0: Tensor, x1: Tensor, t: Tensor) -> PathSample:
        """``x_t = alpha_t x1 + sigma_t x0`` and ``dx_t = d_alpha_t x1 + d_sigma_t x0`` (``algo:training``)."""
        if x0.shape != x1.shape:
            raise ValueError(f"x0 and x1 must have the same shape, got {tuple(x0.shape)} and {tuple(x1.shape)}")
        c = self.coefficients(t, x1)
        return PathSample(
            x0=x0, x1=x1, t=t, x_t=c.alpha_t * x1 + c.sigma_t * x0, dx_t=c.d_alpha_t * x1 + c.d_sigma_t * x0
        )

    # --- conversions between parametrisations (exact for Gaussian paths) ---------------------------------------

    def epsilon_to_velocity(self, eps: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``u = (d_alpha/alpha) x + (d_sigma - d_alpha sigma / alpha) eps`` (from ``x1 = (x - sigma eps)/alpha``)."""
        c = self.coefficients(t, x)
        return (c.d_alpha_t / c.alpha_t) * x + (c.d_sigma_t - c.d_alpha_t * c.sigma_t / c.alpha_t) * eps

    def velocity_to_epsilon(self, u: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``eps = (alpha u - d_alpha x) / (alpha d_sigma - d_alpha sigma)``."""
        c = self.coefficients(t, x)
        return (c.alpha_t * u - c.d_alpha_t * x) / (c.alpha_t * c.d_sigma_t - c.d_alpha_t * c.sigma_t)

    def x1_to_velocity(self, x1: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``u = (d_sigma/sigma) x + (d_alpha - d_sigma alpha / sigma) x1`` (from ``x0 = (x - alpha x1)/sigma``)."""
        c = self.coefficients(t, x)
        return (c.d_sigma_t / c.sigma_t) * x + (c.d_alpha_t - c.d_sigma_t * c.alpha_t / c.sigma_t) * x1

    def velocity_to_x1(self, u: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``x1 = (sigma u - d_sigma x) / (sigma d_alpha - d_sigma alpha)``."""
        c = self.coefficients(t, x)
        return (c.sigma_t * u - c.d_sigma_t * x) / (c.sigma_t * c.d_alpha_t - c.d_sigma_t * c.alpha_t)

    def epsilon_to_x1(self, eps: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``x1 = (x - sigma eps) / alpha``."""
        c = self.coefficients(t, x)
        return (x - c.sigma_t * eps) / c.alpha_t

    def x1_to_epsilon(self, x1: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``eps = (x - alpha x1) / sigma``."""
        c = self.coefficients(t, x)
        return (x - c.alpha_t * x1) / c.sigma_t

    def v_target(self, x0: Tensor, x1: Tensor, t: Tensor | float) -> Tensor:
        """The "v" of v-prediction (Salimans & Ho 2022), in flow time: ``v = alpha x0 - sigma x1``.

        With ``x = alpha x1 + sigma x0`` the pair ``(x, v)`` is a rotation (times ``sqrt(alpha^2 + sigma^2)``)
        of ``(x1, x0)``, so an error in ``v`` moves ``x1_hat`` by at most ``|delta v| / sqrt(alpha^2 + sigma^2)``,
        where an error in ``eps`` moves it by ``sigma / alpha |delta eps|`` (about 150 at VP's ``t = 0``).
        """
        c = self.coefficients(t, x1)
        return c.alpha_t * x0 - c.sigma_t * x1

    def v_to_epsilon(self, v: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``eps = (sigma x + alpha v) / (alpha^2 + sigma^2)``."""
        c = self.coefficients(t, x)
        return (c.sigma_t * x + c.alpha_t * v) / (c.alpha_t**2 + c.sigma_t**2)

    def v_to_x1(self, v: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """``x1 = (alpha x - sigma v) / (alpha^2 + sigma^2)``."""
        c = self.coefficients(t, x)
        return (c.alpha_t * x - c.sigma_t * v) / (c.alpha_t**2 + c.sigma_t**2)

    def velocity_to_score(self, u: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """Lemma 1 solved for the score: ``score = (u - a_t x) / b_t``."""
        return -self.velocity_to_epsilon(u, x, t) / self.coefficients(t, x).sigma_t

    def score_to_velocity(self, score: Tensor, x: Tensor, t: Tensor | float) -> Tensor:
        """Lemma 1: ``u = a_t x + b_t score``, ``a_t = d_alpha/alpha``, ``b_t = (d_alpha sigma - alpha d_sigma) sigma/alpha``."""
        c = self.coefficients(t, x)
        a = c.d_alpha_t / c.alpha_t
        b = (c.d_alpha_t * c.sigma_t - c.alpha_t * c.d_sigma_t) * c.sigma_t / c.alpha_t
        return a * x + b * score
