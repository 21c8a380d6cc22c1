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

Network contract. A conditional network is called ``net(t, x, cond)``, ``cond=None`` meaning
the null condition for the whole batch. A network that also takes ``null_mask`` (bool, shape
``(B,)``: ``True`` replaces that sample's condition by the network's *learned* null token), as
every :class:`gf.nets.VelocityNet` does, gets mixed batches in one forward: per-sample dropout
in training and the guided field as **one** batched forward of ``2B`` samples (conditional and
null stacked). A plain ``net(t, x, cond)`` still works: its batches are split into a
conditional and a null forward (:func:`call_net`). Either way one evaluation of the guided
field counts as one function evaluation (see :mod:`gf.solvers`).
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

import torch
from torch import Tensor, nn

from gf.schedules import GuidanceSchedule, weight_at

__all__ = [
    "sample_null_mask",
    "accepts_null_mask",
    "call_net",
    "index_condition",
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
        if cond.ndim == 0:
            raise ValueError("condition tensors need a batch dimension, got a 0-dim tensor")
        return torch.cat([cond, cond], dim=0)
    if isinstance(cond, dict):
        return {k: stack_conditions(v) for k, v in cond.items()}
    if isinstance(cond, (list, tuple)):
        return type(cond)(stack_conditions(v) for v in cond)
    return cond


def index_condition(cond: Any, idx: Tensor) -> Any:
    """Select the samples ``idx`` of a condition (tensors, dicts, lists and tuples)."""
    if isinstance(cond, Tensor):
        return cond[idx]
    if isinstance(cond, dict):
        return {k: index_condition(v, idx) for k, v in cond.items()}
    if isinstance(cond, (list, tuple)):
        return type(cond)(index_condition(v, idx) for v in cond)
    return cond


_ACCEPTS: dict[Any, bool] = {}


def accepts_null_mask(net: Callable[..., Tensor]) -> bool:
    """Whether ``net`` takes a ``null_mask`` keyword (or ``**kwargs``)."""
    key = type(net) if isinstance(net, nn.Module) else net
    if key not in _ACCEPTS:
        try:
            params = inspect.signature(net.forward if isinstance(net, nn.Module) else net).parameters
            _ACCEPTS[key] = "null_mask" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
        except (TypeError, ValueError):
            _ACCEPTS[key] = True
    return _ACCEPTS[key]


def call_net(net: Callable[..., Tensor], t: Tensor, x: Tensor, cond: Any, null_mask: Tensor | None = None) -> Tensor:
    """``net`` on a batch whose samples marked in ``null_mask`` get the null condition.

    One forward when the net takes ``null_mask``; otherwise a conditional and a null forward on the two parts.
    """
    if cond is None or null_mask is None:
        return net(t, x, cond)
    if accepts_null_mask(net):
        return net(t, x, cond, null_mask=null_mask)
    b = x.shape[0]
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    out = None
    for sel, c in ((~null_mask, cond), (null_mask, None)):
        idx = torch.nonzero(sel).squeeze(1)
        if idx.numel() == 0:
            continue
        part = net(t[idx] if t.ndim == 1 else t, x[idx], index_condition(c, idx) if c is not None else None)
        if out is None:
            out = part.new_empty((b, *part.shape[1:]))
        out[idx] = part
    return out


def _as_weight(guidance: float | Tensor, like: Tensor) -> Tensor | float:
    if isinstance(guidance, Tensor) and guidance.ndim > 0:
        if guidance.shape != (like.shape[0],):
            raise ValueError(f"per-sample guidance must have shape ({like.shape[0]},), got {tuple(guidance.shape)}")
        return guidance.to(like).reshape(-1, *([1] * (like.ndim - 1)))
    return float(guidance)


def guided_velocity(
    net: Callable[..., Tensor], t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor | GuidanceSchedule = 1.0
) -> Tensor:
    """The guided field ``(1 - w) u(t, x, null) + w u(t, x, cond)`` with ``w = guidance`` (``w = 1``: unguided).

    ``t`` is a scalar or ``(B,)`` tensor; ``guidance`` a float, a per-sample ``(B,)`` tensor or a
    :class:`gf.schedules.GuidanceSchedule` ``w(t)``, evaluated at ``t``. With a scalar ``w = 1`` only the
    conditional field is evaluated, with ``w = 0`` (or ``cond=None``) only the null one; otherwise both come
    from a single forward pass on ``2B`` stacked samples.
    """
    guidance = weight_at(guidance, t)
    scalar_w = not (isinstance(guidance, Tensor) and guidance.ndim > 0)
    if cond is None or (scalar_w and float(guidance) == 0.0):
        return net(t, x, None)
    if scalar_w and float(guidance) == 1.0:
        return net(t, x, cond)
    b = x.shape[0]
    w = _as_weight(guidance, x)
    if not accepts_null_mask(net):  # a plain net(t, x, cond): two passes, still one evaluation of the field
        u_null = net(t, x, None)
        return u_null + w * (net(t, x, cond) - u_null)
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    if t.ndim == 1 and t.numel() == 1 and b != 1:
        t = t.reshape(())
    t2 = torch.cat([t, t], dim=0) if t.ndim == 1 else t
    null_mask = torch.zeros(2 * b, dtype=torch.bool, device=x.device)
    null_mask[b:] = True
    out = net(t2, torch.cat([x, x], dim=0), stack_conditions(cond), null_mask=null_mask)
    u_cond, u_null = out[:b], out[b:]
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
