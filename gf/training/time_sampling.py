"""The distribution of training times ``t`` of the CFM loss, and its loss weighting (beyond the paper).

The paper trains with ``t ~ U[0, 1]`` and the plain velocity loss (``algo:training``), the default here. Two other
training-time distributions change which noise levels the net practises most:

* ``logit_normal:M:S`` -- ``t = sigmoid(M + S z)``, ``z ~ N(0, 1)`` (Esser et al. 2024, SD3; F5-TTS): more weight
  in the middle of the path.
* ``knots:cosine:T`` -- the noise levels a DDPM with Nichol & Dhariwal's ``T``-step cosine schedule trains on
  (Decision Diffuser's, :class:`gf.paths.CosineDiffusionScheduler`), put on this model's path: ``k ~ U{0..T-1}``
  and ``t`` the time of the path whose signal-to-noise ratio ``alpha_t^2 / sigma_t^2`` equals the knot's
  ``alpha_bar_k / (1 - alpha_bar_k)`` (on FM-OT ``t = sqrt(ab) / (sqrt(ab) + sqrt(1 - ab))``; a knot noisier than
  the path's ``t = 0``, as the last cosine knot is for VP, whose ``alpha_0`` is only near 0, sits at ``t = 0``).

``loss_weighting="v"`` weights each sample's squared velocity error by ``(alpha^2 + sigma^2) / (d_alpha sigma -
alpha d_sigma)^2``: the weight that makes it the loss of v-prediction (Salimans & Ho 2022) on the path's
variance-preserving rescaling ``x / sqrt(alpha^2 + sigma^2)``, since with ``x`` given a velocity error
``delta u`` is a v error ``delta v = sqrt(alpha^2 + sigma^2) / (d_alpha sigma - alpha d_sigma) delta u`` (on
FM-OT the weight is ``t^2 + (1 - t)^2``). With ``knots:cosine:T`` it makes a flow's objective DDPM-v's, up to the
parametrisation of the output, so a flow can be trained on DDPM-v's training side.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch
from torch import Tensor

from gf.labels import exact_number
from gf.paths import Scheduler, SchedulerOutput, cosine_alpha_bars, time_at_log_snr

__all__ = ["TimeSampler", "UniformTime", "LogitNormalTime", "SNRKnotsTime", "parse_time_sampler", "LOSS_WEIGHTINGS",
           "loss_weight"]

LOSS_WEIGHTINGS = ("none", "v")


class TimeSampler(ABC):
    """Draws the training times ``t`` of a batch (``sample(n, ...)`` -> ``(n,)``)."""

    spec: str

    @abstractmethod
    def sample(self, n: int, device=None, dtype=torch.float32, generator: torch.Generator | None = None) -> Tensor:
        ...


class UniformTime(TimeSampler):
    """``t ~ U[0, 1]`` (the paper's; the same draws as before this option existed)."""

    spec = "uniform"

    def sample(self, n, device=None, dtype=torch.float32, generator=None):
        return torch.rand(n, device=device, dtype=dtype, generator=generator)


class LogitNormalTime(TimeSampler):
    """``t = sigmoid(m + s z)``, ``z ~ N(0, 1)``."""

    def __init__(self, m: float = 0.0, s: float = 1.0) -> None:
        if not (math.isfinite(m) and math.isfinite(s) and s > 0):
            raise ValueError(f"logit_normal needs a finite mean and a std > 0, got {m}, {s}")
        self.m, self.s = float(m), float(s)
        self.spec = f"logit_normal:{exact_number(self.m)}:{exact_number(self.s)}"

    def sample(self, n, device=None, dtype=torch.float32, generator=None):
        z = torch.randn(n, device=device, dtype=dtype, generator=generator)
        return torch.sigmoid(self.m + self.s * z)


class SNRKnotsTime(TimeSampler):
    """The knots of a ``T``-step cosine DDPM schedule at equal signal-to-noise ratio on ``scheduler``'s path."""

    def __init__(self, scheduler: Scheduler, num_timesteps: int = 200) -> None:
        self.num_timesteps = int(num_timesteps)
        ab = cosine_alpha_bars(self.num_timesteps)
        log_snr = torch.log(ab) - torch.log1p(-ab)  # per knot k = 0..T-1
        self.times = time_at_log_snr(scheduler, log_snr)  # float64 flow times, one per knot
        self.spec = f"knots:cosine:{self.num_timesteps}"

    def sample(self, n, device=None, dtype=torch.float32, generator=None):
        k = torch.randint(0, self.num_timesteps, (n,), device=device, generator=generator)
        return self.times.to(device=device)[k].to(dtype)


def parse_time_sampler(spec: str, scheduler: Scheduler) -> TimeSampler:
    """``uniform``, ``logit_normal:M:S`` or ``knots:cosine:T`` (module docstring)."""
    text = str(spec).strip()
    kind, *fields = text.split(":")
    try:
        if kind == "uniform" and not fields:
            return UniformTime()
        if kind == "logit_normal" and len(fields) in (0, 2):
            return LogitNormalTime(*(float(v) for v in fields))
        if kind == "knots" and len(fields) == 2 and fields[0] == "cosine":
            return SNRKnotsTime(scheduler, int(fields[1]))
    except ValueError as e:
        raise ValueError(f"train_time {spec!r}: {e}") from None
    raise ValueError(f"train_time {spec!r}: expected 'uniform', 'logit_normal:M:S' or 'knots:cosine:T'")


def loss_weight(c: SchedulerOutput, weighting: str) -> Tensor | None:
    """The per-sample weight of the squared velocity error (``None``: unweighted); see the module docstring."""
    if weighting == "none":
        return None
    if weighting == "v":
        return (c.alpha_t**2 + c.sigma_t**2) / (c.d_alpha_t * c.sigma_t - c.alpha_t * c.d_sigma_t) ** 2
    raise ValueError(f"loss_weighting must be one of {', '.join(LOSS_WEIGHTINGS)}, got {weighting!r}")
