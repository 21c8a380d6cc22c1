"""The regressor's "sampler": one evaluation of the field at the start, ``x1_hat = u(t = 0, x = 0 | y)``.

A model trained with :class:`gf.training.regression.RegressionObjective` learned ``u(0, 0 | y) = E[x1 | y]``, the
conditional mean of the data (mean squared error to ``x1``, with the net always shown ``t = 0`` and ``x = 0``). Its
"sample" is that prediction: the starting noise ``x0`` is ignored, and one guided evaluation
``(1 - w) u(0, 0) + w u(0, 0 | y)`` is one NFE (CFG stays available: ``w = 1`` is the plain regressor). Known
coordinates are set in the input and kept in the output. Beside a flow it answers "what does the conditioning alone
give": the same net, condition and training compute with no noise to transport.
"""

from __future__ import annotations

import torch

from gf.sampling.base import Sampler, SamplingProblem, register_sampler
from gf.sampling.ode import Known, ODESolution

__all__ = ["RegressSampler"]


@register_sampler
class RegressSampler(Sampler):
    """``x1_hat = u~(0, known.apply(0))`` (module docstring); NFE 1 whatever ``steps`` says."""

    name = "regress"
    description = "a regressor's prediction u(0, 0 | y) (gf.training.regression.RegressionObjective; 1 NFE, no noise)"
    stages = 1
    kind = "ode"
    for_objective = "RegressionObjective"

    def sample(self, problem: SamplingProblem) -> ODESolution:
        x0 = problem.x0
        known = Known.of(problem.known, x0)
        x = torch.zeros_like(x0)
        if known is not None:
            x = known.apply(x)
        t = torch.zeros((), dtype=x0.dtype, device=x0.device)
        x1 = problem.velocity(t, x)
        if known is not None:
            x1 = known.apply(x1)
        grid = torch.tensor([0.0, 1.0], dtype=x0.dtype, device=x0.device)
        traj = torch.stack([x, x1]) if problem.return_trajectory else None
        return ODESolution(x1, 1, grid, traj)
