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

from gf.sampling import options as opt
from gf.sampling.base import Sampler, SamplerOptions, SamplingProblem, register_sampler
from gf.sampling.ode import GridOptions, Known, ODESolution

__all__ = ["MeanFlowSampler", "MeanFlowAncestral"]


@register_sampler
class MeanFlowSampler(Sampler):
    """``x_{i+1} = x_i + (t_{i+1} - t_i) u(x_i, t_i, t_{i+1})`` on the grid ``0 = t_0 < ... < t_K = 1``."""

    name = "meanflow"
    aliases = ("jump",)
    description = "jumps of a MeanFlow model's average velocity u(x, t, r) (1 NFE per step; --steps 1 is one-step)"
    stages = 1
    kind = "jump"
    Options = GridOptions

    def sample(self, problem: SamplingProblem) -> ODESolution:
        if problem.average_velocity is None:
            raise ValueError("solver meanflow needs a two-time model's average velocity u(x, t, r) (a model trained "
                             "with gf.training.meanflow.MeanFlowObjective); this model gives only u(x, t)")
        x0 = problem.x0
        grid = problem.time_grid(self.options.time_grid)
        if grid is None:
            if problem.steps is None or problem.steps < 1:
                raise ValueError(f"solver meanflow needs steps >= 1, got {problem.steps}")
            grid = torch.linspace(0.0, 1.0, problem.steps + 1, dtype=x0.dtype, device=x0.device)
        known = Known.of(problem.known, x0)
        x = known.apply(x0) if known is not None else x0
        states = [x] if problem.return_trajectory else None
        for i in range(grid.numel() - 1):
            t, r = grid[i], grid[i + 1]
            u = problem.average_velocity(t, r, x)
            if known is not None:
                u = known.zero(u)
            x = x + (r - t) * u
            if known is not None:
                x = known.apply(x)
            if states is not None:
                states.append(x)
        traj = torch.stack(states) if states is not None else None
        return ODESolution(x, grid.numel() - 1, grid, traj)


@dataclass(frozen=True)
class JumpAncestralOptions(SamplerOptions):
    temperature: float = opt.TEMPERATURE()
    time_grid: str = opt.TIME_GRID()


@register_sampler
class MeanFlowAncestral(Sampler):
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
    stages = 1
    kind = "jump"
    Options = JumpAncestralOptions

    @classmethod
    def stochastic(cls, options) -> bool:
        return options.temperature > 0

    def sample(self, problem: SamplingProblem) -> ODESolution:
        if problem.average_velocity is None:
            raise ValueError("solver meanflow_ancestral needs a two-time model's average velocity u(x, t, r) (a model "
                             "trained with gf.training.meanflow.MeanFlowObjective); this model gives only u(x, t)")
        if problem.scheduler is None or getattr(problem.scheduler, "discrete", False):
            raise ValueError("solver meanflow_ancestral needs the model's continuous Gaussian path (FM-OT, FM-CS, VP) "
                             f"to re-noise on; got {problem.scheduler!r}")
        temperature = float(self.options.temperature)
        if temperature > 1.0:
            raise ValueError(f"solver meanflow_ancestral: temperature must be in [0, 1] (the share of fresh noise), "
                             f"got {temperature}")
        x0 = problem.x0
        grid = problem.time_grid(self.options.time_grid)
        if grid is None:
            if problem.steps is None or problem.steps < 1:
                raise ValueError(f"solver meanflow_ancestral needs steps >= 1, got {problem.steps}")
            grid = torch.linspace(0.0, 1.0, problem.steps + 1, dtype=x0.dtype, device=x0.device)
        known = Known.of(problem.known, x0)
        x = known.apply(x0) if known is not None else x0
        states = [x] if problem.return_trajectory else None
        one = torch.ones((), dtype=x0.dtype, device=x0.device)
        keep = math.sqrt(max(0.0, 1.0 - temperature**2))
        k = grid.numel() - 1
        for i in range(k):
            t, s = grid[i], grid[i + 1]
            u = problem.average_velocity(t, one, x)
            if known is not None:
                u = known.zero(u)
            x1_hat = x + (1 - t) * u
            if i == k - 1 or bool(s >= 1):
                x = x1_hat
            else:
                ct, cs = problem.scheduler(t), problem.scheduler(s)
                eps_hat = (x - ct.alpha_t * x1_hat) / ct.sigma_t.clamp(min=torch.finfo(x.dtype).eps)
                eps = keep * eps_hat
                if temperature > 0:
                    z = torch.randn(x.shape, dtype=x.dtype, device=x.device, generator=problem.generator)
                    eps = eps + temperature * z
                x = cs.alpha_t * x1_hat + cs.sigma_t * eps
            if known is not None:
                x = known.apply(x)
            if states is not None:
                states.append(x)
        traj = torch.stack(states) if states is not None else None
        return ODESolution(x, k, grid, traj)
