"""Autoguidance (Karras et al. 2024, "Guiding a diffusion model with a bad version of itself").

The guided field extrapolates from a weaker version of the same model -- the **guide** -- instead of from the
model's own unconditional field::

    u~_t(x | y) = (1 - w) u_guide_t(x | y) + w u_t(x | y)

with the paper's convention of :mod:`gf.guidance.field`: ``w = 1`` is the model alone (unguided), ``w = 0`` the
guide alone, ``w > 1`` pushes samples away from the guide's errors. Both fields see the same condition (an
unconditional model can be autoguided too: ``cond=None`` on both). Schedules and intervals
(:mod:`gf.guidance.schedules`) give ``w(t)``; where ``w(t) = 1`` (outside an interval) the guide is not run.

Karras et al.: the guide is a smaller and/or shorter-trained model of the same family, on the same data and
condition; its errors should be of the same kind as the model's, only larger. EMA length matters (a shorter EMA for
the guide helped them), and the best ``w`` is usually modest (about 2-3 on ImageNet-512).

**How a guide travels.** A :class:`gf.sampling.SampleSpec` names its guide by a key (``spec.guide``, the guide's
weights hash: result rows and ``--resume`` keys hold it, so two guides are never mixed), and the module resolves the
key through :func:`registered_guide` when it samples: a guide is loaded once (:func:`register_guide`, or
``gf.evaluation.load_guide(PATH, model)`` which also checks it against the model with :func:`check_guide`) and then
named per call; nothing is set on the model.

**Counts.** One evaluation of the guided field is one NFE, as for CFG. The network forward passes differ:
:func:`autoguided_velocity` runs two nets on ``B`` samples (one where ``w = 1``), CFG one batched ``2B`` pass (or
two ``B`` passes); :func:`gf.guidance.field.counting_forwards` counts them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor

from gf.guidance.schedules import GuidanceSchedule, weight_at

__all__ = ["Autoguided", "autoguided_velocity", "register_guide", "registered_guide", "unregister_guide",
           "registered_guides", "check_guide"]


@dataclass(frozen=True, eq=False)
class Autoguided:
    """The guidance of one solve with a guide: the weight (a float, a per-sample ``(B,)`` tensor or a schedule) and
    the guide's network ``guide(t, x, cond)``. :func:`gf.guidance.field.guided_velocity` given one computes
    :func:`autoguided_velocity`."""

    weight: float | Tensor | GuidanceSchedule
    guide: Callable[..., Tensor]


def autoguided_velocity(net: Callable[..., Tensor], guide: Callable[..., Tensor], t: Tensor, x: Tensor, cond: Any,
                        weight: float | Tensor | GuidanceSchedule) -> Tensor:
    """``(1 - w) guide(t, x, cond) + w net(t, x, cond)`` with ``w = weight`` at ``t``; only ``net`` where ``w = 1``
    and only ``guide`` where ``w = 0`` (scalar weights)."""
    from gf.guidance.field import _as_weight, _count_forwards

    w = weight_at(weight, t)
    scalar = not (isinstance(w, Tensor) and w.ndim > 0)
    if scalar and float(w) == 1.0:
        _count_forwards(1)
        return net(t, x, cond)
    if scalar and float(w) == 0.0:
        _count_forwards(1)
        return guide(t, x, cond)
    _count_forwards(2)
    u_guide = guide(t, x, cond)
    return torch.lerp(u_guide, net(t, x, cond), _as_weight(w, x))


# key (the guide's weights hash) -> the loaded guide module
_GUIDES: dict[str, Any] = {}


def register_guide(key: str, module: Any) -> str:
    """Make ``module`` (a loaded :class:`gf.module.GuidedFlowModule` or subclass, in eval mode) the guide named
    ``key`` in specs (``spec.replace(guide=key)``); returns ``key``. Registering other weights under a key in use is
    an error (a key names one set of weights)."""
    if not isinstance(key, str) or not key:
        raise ValueError(f"a guide's key is a non-empty string (its weights hash), got {key!r}")
    old = _GUIDES.get(key)
    if old is not None and old is not module:
        raise ValueError(f"guide key {key[:12]}... is already registered for other weights")
    _GUIDES[key] = module
    return key


def registered_guide(key: str) -> Any:
    """The guide module registered under ``key`` (a spec's ``guide``), or an error saying how to load one."""
    try:
        return _GUIDES[key]
    except KeyError:
        raise LookupError(f"spec.guide = {key[:16]}...: no guide with these weights is loaded in this process; load "
                          "it with gf.evaluation.load_guide(PATH, model) (gf sample / gf evaluate: --guide-ckpt PATH; "
                          "a callback: guide: PATH)") from None


def unregister_guide(key: str) -> None:
    """Forget the guide ``key`` (its module is freed once nothing else holds it)."""
    _GUIDES.pop(key, None)


def registered_guides() -> dict[str, Any]:
    """The registered guides by key (a copy)."""
    return dict(_GUIDES)


def _condition_signature(net: Any) -> dict[str, Any]:
    """What says which condition a net takes: its ``condition`` kind, the class counts of its class embeddings (any
    submodule with an integer ``num_classes``) and the sizes it declares (``cond_dim``, ``vocab_size``,
    ``context_dim``), those it has."""
    out: dict[str, Any] = {"condition": getattr(net, "condition", None)}
    modules = net.modules() if hasattr(net, "modules") else [net]
    classes = sorted({m.num_classes for m in modules if isinstance(getattr(m, "num_classes", None), int)})
    if classes:
        out["num_classes"] = classes[0] if len(classes) == 1 else classes
    for name in ("cond_dim", "vocab_size", "context_dim"):
        if hasattr(net, name):
            out[name] = getattr(net, name)
    return out


def check_guide(model: Any, guide: Any, guide_name: str = "the guide") -> None:
    """Refuse a guide that does not share the model's kind of module, output (``prediction``), path (scheduler),
    data shape and condition; the error names what differs and both values."""
    def fail(what: str, a: Any, b: Any) -> None:
        raise ValueError(f"{guide_name} cannot guide this model: its {what} is {b!r}, the model's {a!r} (a guide must "
                         "share the model's module class, output, path, data shape and condition)")

    if type(model) is not type(guide):
        fail("module class", type(model).__name__, type(guide).__name__)
    pm, pg = getattr(model, "prediction", "velocity"), getattr(guide, "prediction", "velocity")
    if pm != pg:
        fail("prediction", pm, pg)
    if repr(getattr(model, "scheduler", None)) != repr(getattr(guide, "scheduler", None)):
        fail("path (scheduler)", repr(getattr(model, "scheduler", None)), repr(getattr(guide, "scheduler", None)))
    sm, sg = getattr(model, "data_shape", None), getattr(guide, "data_shape", None)
    if sm is not None and sg is not None and tuple(sm) != tuple(sg):
        fail("data shape", tuple(sm), tuple(sg))
    cm, cg = _condition_signature(model.net), _condition_signature(guide.net)
    for name in sorted(set(cm) | set(cg)):
        if cm.get(name) != cg.get(name):
            fail(f"net's {name}", cm.get(name), cg.get(name))
