"""A regressor under the flow's API: the same net, condition, dropout and compute, trained by mean squared error to
the data, so that a table can show what the conditioning alone gives beside the flow (e.g. the TTS error split).

The net is always called at ``t = 0`` on ``x = 0`` (known coordinates set, as in the CFM loss), and regressed on
the data itself::

    loss = mean_{free coordinates} || u_theta(0, 0 | y_b) - x1 ||^2,      y_b = null with probability p_uncond

so ``u_theta(0, 0 | y) -> E[x1 | y]`` (and ``u_theta(0, 0 | null) -> E[x1]``). With FM-OT that is exactly the
velocity at ``t = 0`` of the deterministic path from ``x0 = 0``: one Euler step from zero lands on the prediction.
It samples with :class:`gf.sampling.regress.RegressSampler` (``solver: regress``, 1 NFE, the noise ignored); CFG on
its two predictions is available as everywhere (``w = 1``: the regressor alone). Loss mask and known coordinates are
those of the CFM loss (:func:`gf.training.objective.free_coordinates`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from gf.training.objective import TrainingObjective, masked_mean

__all__ = ["RegressionObjective"]


class RegressionObjective(TrainingObjective):
    """Mean squared error of ``net(0, 0 | y)`` to ``x1`` (module docstring); samples with ``solver: regress``."""

    default_solver = "regress"
    solvers = ("regress",)

    def __repr__(self) -> str:
        return "RegressionObjective()"

    def loss(self, module: Any, x1: Tensor, cond: Any, generator: torch.Generator | None = None, known: Any = None,
             loss_mask: Tensor | None = None) -> Tensor:
        from gf.guidance import call_net, sample_null_mask

        b = x1.shape[0]
        x = torch.zeros_like(x1)
        if known is not None:
            x = known.apply(x)
        t = torch.zeros(b, dtype=x1.dtype, device=x1.device)
        null_mask = sample_null_mask(b, module.p_uncond, device=x1.device, generator=generator)
        pred = call_net(module.net, t, x, cond, null_mask if cond is not None else None)
        return masked_mean((pred - x1) ** 2, known, loss_mask)
