"""The contract every ``gf`` network follows.

``net(t, x, cond=None, null_mask=None, r=None) -> Tensor`` with the shape of ``x``:

* ``t``: time in [0, 1], a scalar or a ``(B,)`` tensor (:meth:`VelocityNet.batch_time` broadcasts it);
* ``cond``: the condition (class labels, a vector, a dict of tensors...), ``None`` for the null condition;
* ``null_mask``: optional bool ``(B,)``; ``True`` replaces that sample's condition by the learned null token;
* ``r``: a second time (MeanFlow's average velocity ``u(x, t, r)`` over ``[t, r]``, :mod:`gf.training.meanflow`),
  read only by a net built with ``two_time=True``, which embeds ``h = r - t`` (:meth:`VelocityNet.interval_term`;
  ``r=None`` is ``r = t``, the instantaneous velocity). A net built without it refuses ``r``; its parameters and
  outputs are those it had before two-time nets existed, so its checkpoints load and sample as they did.

The output is a velocity for :class:`gf.module.GuidedFlowModule` and a noise prediction for
:class:`gf.diffusion.DiffusionModule`; the network does not need to know which.
"""

from __future__ import annotations

import inspect
from abc import abstractmethod
from typing import Any

import torch
from torch import Tensor, nn


class VelocityNet(nn.Module):
    """Base class for ``gf`` networks; records its constructor arguments in ``init_args``.

    The recorded ``class_path`` / ``init_args`` let a checkpoint rebuild the network with no config at hand.
    """

    def __new__(cls, *args: Any, **kwargs: Any):
        obj = super().__new__(cls)
        try:
            bound = inspect.signature(cls.__init__).bind(obj, *args, **kwargs)
        except TypeError:  # copy/pickle reconstruct with no arguments; the copied __dict__ brings _gf_init_args
            return obj
        bound.apply_defaults()
        params = inspect.signature(cls.__init__).parameters
        init_args: dict[str, Any] = {}
        for name, value in list(bound.arguments.items())[1:]:
            if params[name].kind is inspect.Parameter.VAR_KEYWORD:
                init_args.update(value)
            elif params[name].kind is not inspect.Parameter.VAR_POSITIONAL:
                init_args[name] = value
        object.__setattr__(obj, "_gf_init_args", init_args)
        return obj

    #: what the net is conditioned on, for tools that build conditions (``gf sample``): ``"class"`` labels, a
    #: ``"vector"``, a ``"dict"`` of tensors, ``"none"`` or ``"unknown"``; :func:`condition_kind` reads it
    condition: str = "unknown"

    @property
    def init_args(self) -> dict[str, Any]:
        return dict(self._gf_init_args)

    @property
    def class_path(self) -> str:
        return f"{type(self).__module__}.{type(self).__qualname__}"

    @staticmethod
    def batch_time(t: Tensor | float, x: Tensor) -> Tensor:
        """``t`` as a ``(B,)`` tensor on ``x``'s device and dtype."""
        t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        return t.expand(x.shape[0]) if t.ndim == 0 else t

    @property
    def two_time(self) -> bool:
        """Whether the net takes a second time ``r`` (built with ``two_time=True``: its submodule ``interval_emb``)."""
        return self._modules.get("interval_emb") is not None

    def interval_term(self, t: Tensor | float, r: Tensor | float | None, x: Tensor) -> Tensor | None:
        """What a two-time net adds to its time embedding: ``interval_emb(r - t)`` (``r=None``: ``r = t``); ``None``
        for a one-time net given no ``r``. A one-time net given ``r`` is an error naming the fix."""
        emb = self._modules.get("interval_emb")
        if emb is None:
            if r is not None:
                raise ValueError(f"{type(self).__name__} was built with one time (two_time=False) and cannot take a "
                                 "second time r; a two-time (MeanFlow) model needs the net's two_time: true")
            return None
        t = self.batch_time(t, x)
        h = torch.zeros_like(t) if r is None else self.batch_time(r, x) - t
        return emb(h)

    @abstractmethod
    def forward(self, t: Tensor, x: Tensor, cond: Any = None, null_mask: Tensor | None = None,
                r: Tensor | None = None) -> Tensor:
        ...


def condition_kind(net: nn.Module) -> str:
    """``"class"`` (a net with a class embedding), ``"vector"``, ``"dict"``, ``"none"`` (unconditional) or
    ``"unknown"`` (a net that does not say): what ``net(t, x, cond)`` takes as ``cond``."""
    from gf.nets.embeddings import ClassEmbedding

    if any(isinstance(m, ClassEmbedding) for m in net.modules()):
        return "class"
    kind = getattr(net, "condition", None)
    if kind == "class" or (kind == "vector" and getattr(net, "cond_emb", True) is None):
        return "none"  # a conditional architecture built without its condition
    return kind if isinstance(kind, str) else "unknown"
