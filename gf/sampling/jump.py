"""Jump samplers: a two-time model's average velocity ``u(x, t, r)`` (:mod:`gf.training.meanflow`) carries the state
across whole intervals, ``x_r = x_t + (r - t) u(x_t, t, r)``, so one to a few evaluations sample.

``meanflow`` jumps over the ``steps`` intervals of its time grid (uniform by default; ``--time-grid`` as the ODE
solvers take it), one evaluation of the guided average velocity each (NFE = steps; CFG's batched pass counts one,
as everywhere). Known coordinates are reset after every jump (the average velocity a model trained with them
learned is zero there).

``meanflow_ancestral`` injects noise: each step jumps to the data, ``x1_hat = x + (1 - t) u(x, t, 1)``, and
re-noises ``x1_hat`` to the next grid time on the model's path, with fresh noise of temperature ``T`` mixed into the
noise the state implies (the multistep sampling of consistency models, Song et al. 2023).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from gf.sampling import options as opt
from gf.sampling.base import Sampler, SamplerOptions, SamplingProblem, register_sampler
from gf.sampling.ode import GridOptions, Known, ODESolution

__all__ = ["JumpSampler", "MeanFlowSampler", "MeanFlowAncestral"]


class JumpSampler(Sampler):
    """A sampler of a two-time model's average velocity over a grid ``0 = t_0 < ... < t_K = 1`` (the time grid of
    ``time_grid``, else ``steps`` uniform steps): a new one is a subclass with :meth:`jump` (one evaluation of the
    average velocity each), and :func:`register_sampler`. Known coordinates are reset after every jump."""

    stages = 1
    kind = "jump"

    def check(self, problem: SamplingProblem) -> None:
        """Refuse a problem this sampler cannot sample (a ``ValueError`` naming what it needs)."""

    def jump(self, problem: SamplingProblem, known: Known | None, x: Tensor, t: Tensor, r: Tensor,
             last: bool) -> Tensor:
        """The state at ``r`` from ``x`` at ``t`` (``last``: ``r`` is the grid's end)."""
        raise NotImplementedError

    def sample(self, problem: SamplingProblem) -> ODESolution:
        if problem.average_velocity is None:
            raise ValueError(f"solver {self.name} needs a two-time model's average velocity u(x, t, r) (a model "
                             "trained with gf.training.meanflow.MeanFlowObjective); this model gives only u(x, t)")
        self.check(problem)
        x0 = problem.x0
        grid = problem.time_grid(self.options.time_grid)
        if grid is None:
            if problem.steps is None or problem.steps < 1:
                raise ValueError(f"solver {self.name} needs steps >= 1, got {problem.steps}")
            grid = torch.linspace(0.0, 1.0, problem.steps + 1, dtype=x0.dtype, device=x0.device)
        known = Known.of(problem.known, x0)
        x = known.apply(x0) if known is not None else x0
        states = [x] if problem.return_trajectory else None
        k = grid.numel() - 1
        for i in range(k):
            x = self.jump(problem, known, x, grid[i], grid[i + 1], i == k - 1)
            if known is not None:
                x = known.apply(x)
            if states is not None:
                states.append(x)
        traj = torch.stack(states) if states is not None else None
        return ODESolution(x, k, grid, traj)

    @staticmethod
    def average_velocity(problem: SamplingProblem, known: Known | None, x: Tensor, t: Tensor, r: Tensor) -> Tensor:
        """The guided ``u(x, t, r)`` (one NFE), zero at the known coordinates."""
        u = problem.average_velocity(t, r, x)
        return known.zero(u) if known is not None else u


@register_sampler
class MeanFlowSampler(JumpSampler):
    """``x_{i+1} = x_i + (t_{i+1} - t_i) u(x_i, t_i, t_{i+1})`` on the grid ``0 = t_0 < ... < t_K = 1``."""

    name = "meanflow"
    aliases = ("jump",)
    description = "jumps of a MeanFlow model's average velocity u(x, t, r) (1 NFE per step; --steps 1 is one-step)"
    Options = GridOptions

    def jump(self, problem, known, x, t, r, last):
        return x + (r - t) * self.average_velocity(problem, known, x, t, r)


@dataclass(frozen=True)
class JumpAncestralOptions(SamplerOptions):
    temperature: float = opt.TEMPERATURE()
    time_grid: str = opt.TIME_GRID()


@register_sampler
class MeanFlowAncestral(JumpSampler):
    """Jump to the data, then re-noise on the path: the multistep sampling of consistency models on a MeanFlow model.

    At each grid time ``t_i`` (``0 = t_0 < ... < t_K = 1``), one evaluation of the guided average velocity over
    ``[t_i, 1]`` predicts the data, ``x1_hat = x + (1 - t_i) u(x, t_i, 1)`` (the flow map to ``t = 1``, MeanFlow's
    ``z_r = z_t - (t - r) u`` in our time direction). The noise it implies on the path ``x = alpha_t x1 + sigma_t
    eps`` is ``eps_hat = (x - alpha_t x1_hat) / sigma_t``; the next state is

        x_{i+1} = alpha_{t_{i+1}} x1_hat + sigma_{t_{i+1}} (sqrt(1 - T^2) eps_hat + T z),   z ~ N(0, I),

    and the last step returns ``x1_hat``. ``T = 1`` draws fresh noise at every step (Song et al. 2023, Algorithm 1);
    ``T = 0`` keeps the implied noise (deterministic: on FM-OT, a jump along ``u(x, t_i, 1)`` to ``t_{i+1}``);
    in between the mix keeps the noise's variance. One step is :class:`MeanFlowSampler`'s one step. NFE = steps.
    Known coordinates are reset after every step, as in :class:`MeanFlowSampler`.
    """

    name = "meanflow_ancestral"
    aliases = ("jump_ancestral",)
    description = ("MeanFlow jumps to the data, u(x, t, 1), re-noised to the next time with noise of temperature T "
                   "mixed into the implied noise (consistency models' multistep sampling; 1 NFE per step)")
    Options = JumpAncestralOptions

    @classmethod
    def stochastic(cls, options) -> bool:
        return options.temperature > 0

    def check(self, problem: SamplingProblem) -> None:
        if problem.scheduler is None or getattr(problem.scheduler, "discrete", False):
            raise ValueError("solver meanflow_ancestral needs the model's continuous Gaussian path (FM-OT, FM-CS, VP) "
                             f"to re-noise on; got {problem.scheduler!r}")
        if self.options.temperature > 1.0:
            raise ValueError(f"solver meanflow_ancestral: temperature must be in [0, 1] (the share of fresh noise), "
                             f"got {self.options.temperature}")

    def jump(self, problem, known, x, t, s, last):
        one = torch.ones((), dtype=x.dtype, device=x.device)
        x1_hat = x + (1 - t) * self.average_velocity(problem, known, x, t, one)
        if last:  # the grid ends at t = 1
            return x1_hat
        temperature = float(self.options.temperature)
        ct, cs = problem.scheduler(t), problem.scheduler(s)
        eps = (x - ct.alpha_t * x1_hat) / ct.sigma_t.clamp(min=torch.finfo(x.dtype).eps)  # the implied noise
        eps = math.sqrt(max(0.0, 1.0 - temperature**2)) * eps
        if temperature > 0:
            eps = eps + temperature * torch.randn(x.shape, dtype=x.dtype, device=x.device, generator=problem.generator)
        return cs.alpha_t * x1_hat + cs.sigma_t * eps
