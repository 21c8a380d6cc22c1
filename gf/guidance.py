"""Classifier-free guidance for velocity fields (the paper's ``e:tilde_ut``).

Convention (the paper's, used everywhere in ``gf``)::

    u~_t(x | y) = (1 - w) u_t(x | null) + w u_t(x | y)

* ``w = 1`` is **unguided** conditional sampling (only the conditional field),
* ``w = 0`` is unconditional sampling,
* ``w > 1`` pushes samples away from the unconditional distribution.

Other libraries parametrise the same field differently; convert explicitly:

* diffusers' ``guidance_scale`` ``s`` computes ``u + s (u_c - u)`` which is the same
  field with ``w = s`` (:func:`from_diffusers_scale`, :func:`to_diffusers_scale`);
* Meta's ``flow_matching`` ``cfg_scale`` ``c`` computes ``(1 + c) u_c - c u``, so
  ``w = c + 1`` (:func:`from_meta_cfg_scale`, :func:`to_meta_cfg_scale`).

Network contract. A conditional network is called ``net(t, x, cond, null_mask=None)``:
``cond=None`` means the null condition for the whole batch; ``null_mask`` (bool,
shape ``(B,)``) replaces the condition by the network's *learned* null token for
the marked samples. The guided field is evaluated with **one** batched forward of
``2B`` samples (conditional and null stacked), which counts as one function
evaluation (see :mod:`gf.solvers`).
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor

__all__ = [
    "sample_null_mask",
    "guided_velocity",
    "stack_conditions",
    "batch_size_of",
    "from_diffusers_scale",
    "to_diffusers_scale",
    "from_meta_cfg_scale",
    "to_meta_cfg_scale",
]


def sample_null_mask(
    batch_size: int, p_uncond: float, device: torch.device | str | None = None, generator: torch.Generator | None = None
) -> Tensor:
    """Per-sample condition dropout: ``b_i ~ Bernoulli(p_uncond)`` independently for each sample (``e:cfm_loss``).

    Returns a bool tensor of shape ``(batch_size,)``; ``True`` marks samples trained with the null condition.
    """
    if not 0.0 <= p_uncond <= 1.0:
        raise ValueError(f"p_uncond must be in [0, 1], got {p_uncond}")
    u = torch.rand(batch_size, device=device, generator=generator)
    return u < p_uncond


def batch_size_of(cond: Any) -> int | None:
    """The leading dimension of a condition (a tensor, or a dict/list/tuple of tensors)."""
    if isinstance(cond, Tensor):
        return cond.shape[0]
    if isinstance(cond, dict):
        for v in cond.values():
            n = batch_size_of(v)
            if n is not None:
                return n
    if isinstance(cond, (list, tuple)):
        for v in cond:
            n = batch_size_of(v)
            if n is not None:
                return n
    return None


def stack_conditions(cond: Any) -> Any:
    """Concatenate a condition with itself along the batch dimension (tensors, dicts, lists and tuples)."""
    if isinstance(cond, Tensor):
        return torch.cat([cond, cond], dim=0)
    if isinstance(cond, dict):
        return {k: stack_conditions(v) for k, v in cond.items()}
    if isinstance(cond, (list, tuple)):
        return type(cond)(stack_conditions(v) for v in cond)
    return cond


def _as_weight(guidance: float | Tensor, like: Tensor) -> Tensor | float:
    if isinstance(guidance, Tensor) and guidance.ndim > 0:
        if guidance.shape != (like.shape[0],):
            raise ValueError(f"per-sample guidance must have shape ({like.shape[0]},), got {tuple(guidance.shape)}")
        return guidance.to(like).reshape(-1, *([1] * (like.ndim - 1)))
    return float(guidance)


def guided_velocity(
    net: Callable[..., Tensor], t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor = 1.0
) -> Tensor:
    """The guided field ``(1 - w) u(t, x, null) + w u(t, x, cond)`` with ``w = guidance`` (``w = 1``: unguided).

    ``t`` is a scalar or ``(B,)`` tensor; ``guidance`` a float or a per-sample ``(B,)`` tensor. With a scalar
    ``w = 1`` only the conditional field is evaluated, with ``w = 0`` (or ``cond=None``) only the null one;
    otherwise both come from a single forward pass on ``2B`` stacked samples.
    """
    scalar_w = not (isinstance(guidance, Tensor) and guidance.ndim > 0)
    if cond is None or (scalar_w and float(guidance) == 0.0):
        return net(t, x, None)
    if scalar_w and float(guidance) == 1.0:
        return net(t, x, cond)
    b = x.shape[0]
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    t2 = torch.cat([t, t], dim=0) if t.ndim == 1 else t
    null_mask = torch.zeros(2 * b, dtype=torch.bool, device=x.device)
    null_mask[b:] = True
    out = net(t2, torch.cat([x, x], dim=0), stack_conditions(cond), null_mask=null_mask)
    u_cond, u_null = out[:b], out[b:]
    w = _as_weight(guidance, x)
    return u_null + w * (u_cond - u_null)


def from_diffusers_scale(guidance_scale: float) -> float:
    """diffusers' ``guidance_scale`` (``u + s (u_c - u)``) to the paper's ``w``: ``w = s``."""
    return float(guidance_scale)


def to_diffusers_scale(w: float) -> float:
    """The paper's ``w`` to diffusers' ``guidance_scale``: ``s = w``."""
    return float(w)


def from_meta_cfg_scale(cfg_scale: float) -> float:
    """Meta flow_matching's ``cfg_scale`` (``(1 + c) u_c - c u``) to the paper's ``w``: ``w = c + 1``."""
    return float(cfg_scale) + 1.0


def to_meta_cfg_scale(w: float) -> float:
    """The paper's ``w`` to Meta flow_matching's ``cfg_scale``: ``c = w - 1``."""
    return float(w) - 1.0
