"""Jump samplers: a two-time model's average velocity ``u(x, t, r)`` (:mod:`gf.training.meanflow`) carries the state
across whole intervals, ``x_r = x_t + (r - t) u(x_t, t, r)``, so one to a few evaluations sample.

``meanflow`` jumps over the ``steps`` intervals of its time grid (uniform by default; ``--time-grid`` as the ODE
solvers take it), one evaluation of the guided average velocity each (NFE = steps; CFG's batched pass counts one,
as everywhere). Known coordinates are reset after every jump (the average velocity a model trained with them
learned is zero there).
"""

from __future__ import annotations

import torch

from gf.sampling.base import Sampler, SamplingProblem, register_sampler
from gf.sampling.ode import GridOptions, Known, ODESolution

__all__ = ["MeanFlowSampler"]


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
