"""Training objectives other than the paper's CFM loss, chosen by ``GuidedFlowModule(objective=...)``.

The CFM loss of ``e:cfm_loss`` is the module's own (:meth:`gf.module.GuidedFlowModule.loss`, ``objective=None``).
An objective is one class with :meth:`TrainingObjective.loss`, given the module (its net, path, training-time
distribution and ``p_uncond``) and the batch with the module's ``known`` coordinates and ``loss_mask``, as the CFM
loss is; a config names it by ``class_path`` (``model.init_args.objective``) and the checkpoint records it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import Tensor

__all__ = ["TrainingObjective", "free_coordinates", "masked_mean", "masked_mean_per_sample", "log_objective_metric"]


class TrainingObjective(ABC):
    """One training objective of a :class:`gf.module.GuidedFlowModule` (module docstring)."""

    #: the sampler a model trained with this objective samples with when its config names none
    default_solver: str | None = None
    #: the samplers a model trained with this objective can sample with (``None``: any)
    solvers: tuple[str, ...] | None = None

    def check_module(self, module: Any) -> None:
        """Refuse a module this objective cannot train (a ``ValueError`` naming the module and the fix)."""

    @abstractmethod
    def loss(self, module: Any, x1: Tensor, cond: Any, generator: torch.Generator | None = None, known: Any = None,
             loss_mask: Tensor | None = None) -> Tensor:
        """The scalar loss of a batch ``x1`` with conditions ``cond``; ``known`` is ``None`` or a
        :class:`gf.sampling.ode.Known` already on ``x1``'s device (the module converts it)."""


def free_coordinates(err: Tensor, known: Any = None, loss_mask: Tensor | None = None) -> Tensor:
    """``err``'s shape, in its dtype: 1 where a coordinate counts in a loss (not in ``known``, in ``loss_mask``), else
    0 -- the rule of the CFM loss (:meth:`gf.module.GuidedFlowModule.regression_loss`) and of every objective."""
    free = torch.ones((), dtype=torch.bool, device=err.device)
    if known is not None:
        free = free & ~known.mask
    if loss_mask is not None:
        free = free & loss_mask.to(device=err.device, dtype=torch.bool)
    return free.expand_as(err).to(err.dtype)


def masked_mean(err: Tensor, known: Any = None, loss_mask: Tensor | None = None) -> Tensor:
    """The scalar mean of ``err`` over its :func:`free_coordinates` (all of them when both are ``None``)."""
    if known is None and loss_mask is None:
        return torch.mean(err)
    free = free_coordinates(err, known, loss_mask)
    return (err * free).sum() / free.sum().clamp(min=1.0)


def masked_mean_per_sample(err: Tensor, known: Any = None, loss_mask: Tensor | None = None) -> Tensor:
    """``(B,)``: each sample's mean of ``err`` over its :func:`free_coordinates`."""
    free = free_coordinates(err, known, loss_mask)
    dims = tuple(range(1, err.ndim))
    return (err * free).sum(dims) / free.sum(dims).clamp(min=1.0)


def log_objective_metric(module: Any, name: str, value: Tensor, batch_size: int) -> None:
    """Log ``{stage}/{name}`` (``train``, ``val`` or ``test``) from inside an objective's loss while a Lightning
    ``Trainer`` runs ``module``; nothing when none does (a loss called by hand, sampling). A diagnostic beside the loss
    the objective returns, e.g. an unweighted error where the loss is adaptively weighted."""
    trainer = getattr(module, "_trainer", None)
    if trainer is None:
        return
    if trainer.training:
        stage = "train"
    elif trainer.validating or trainer.sanity_checking:
        stage = "val"
    elif trainer.testing:
        stage = "test"
    else:
        return
    module.log(f"{stage}/{name}", value.detach(), batch_size=batch_size, sync_dist=stage != "train")
