"""The SDE sampler's diffusion coefficients ``w(t) >= 0`` (the noise is ``T sqrt(2 w) dW``; :mod:`gf.sampling.path`).

``sigma`` = ``norm sigma_t`` (SiT's default), ``sbdm`` = ``norm (sigma_t^2 d_alpha_t / alpha_t - sigma_t d_sigma_t)``
(the coefficient of DDPM's reverse SDE, Lemma 1's ``b_t``; 0 where ``alpha_t = 0``), ``constant`` = ``norm``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import torch
from torch import Tensor

from gf.paths import SchedulerOutput

__all__ = ["SDEDiffusion", "SigmaDiffusion", "SBDMDiffusion", "ConstantDiffusion", "SDE_DIFFUSIONS", "SDE_LAST_STEPS"]

#: the SDE's deterministic last steps: the drift without noise (SiT's), the ODE's Euler step, or x1_hat
SDE_LAST_STEPS: tuple[str, ...] = ("mean", "euler", "tweedie")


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
