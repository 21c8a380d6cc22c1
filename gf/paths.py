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

import torch
from torch import Tensor

__all__ = [
    "SchedulerOutput",
    "Scheduler",
    "CondOTScheduler",
    "CosineScheduler",
    "VPScheduler",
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
