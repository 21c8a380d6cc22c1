"""Guidance per condition part: one weight for each part of a condition that has several (the text and the audio
prompt of TTS), nested in a given order (Liu et al. 2022, "Compositional Visual Generation with Composable Diffusion
Models"; Brooks et al. 2023, InstructPix2Pix's two-weight CFG), in the paper's convention (``w = 1``: unguided)::

    u~ = u(c_{<1}) + sum_{k=1..K} w_k [ u(c_{<=k}) - u(c_{<k}) ]

where ``c_{<=k}`` keeps the first ``k`` named parts and drops the others that are named (parts not named are always
kept). For two parts, text then prompt::

    u~ = u(null, null) + w_text [u(text, null) - u(null, null)] + w_prompt [u(text, prompt) - u(text, null)]

With every ``w_k = w`` the sum telescopes to ``(1 - w) u(c_{<1}) + w u(c)``, classifier-free guidance with the named
parts dropped together (so ``parts:text=w:prompt=w`` is CFG at ``w`` for a net whose null drops both); with every
``w_k = 1`` it is the conditional field alone (one forward). ``w_prompt = 1`` guides the text only, on top of the
prompt-conditioned field.

**Net contract.** The net declares ``condition_parts`` (a tuple of names) and ``drop_condition(cond, parts) -> cond``,
which returns the condition with the named parts replaced by the null (and every other part kept). The ``K + 1``
conditions are evaluated as one batched forward of ``(K + 1) B`` samples: one NFE, one network forward
(:func:`gf.guidance.field.counting_forwards`).

**As a string** (configs, ``--guidance``; :func:`gf.guidance.schedules.parse_guidance`): ``parts:text=2:prompt=1.5``
(the order is the nesting order). Weights are constants; a schedule per part is not supported, nor a guide
(autoguidance) at the same time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import torch
from torch import Tensor

from gf.labels import exact_number

__all__ = ["PartGuidance", "part_guided_velocity", "concat_conditions", "parse_part_guidance"]


@dataclass(frozen=True)
class PartGuidance:
    """The weights of :func:`part_guided_velocity`: ``((part, w), ...)`` in nesting order (module docstring)."""

    weights: tuple[tuple[str, float], ...]

    def __post_init__(self) -> None:
        if not self.weights:
            raise ValueError("part guidance needs at least one part=weight (e.g. parts:text=2:prompt=1.5)")
        names = [p for p, _ in self.weights]
        if len(set(names)) != len(names):
            raise ValueError(f"part guidance names a part twice: {names}")
        for name, w in self.weights:
            if not name or not name.replace("_", "").isalnum():
                raise ValueError(f"part guidance: part name {name!r} must be a non-empty identifier")
            if not math.isfinite(float(w)):
                raise ValueError(f"part guidance weight of {name!r} must be a finite number, got {w}")
        object.__setattr__(self, "weights", tuple((str(p), float(w)) for p, w in self.weights))

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(p for p, _ in self.weights)

    @property
    def spec(self) -> str:
        """The string :func:`gf.guidance.schedules.parse_guidance` turns back into this guidance."""
        return "parts:" + ":".join(f"{p}={exact_number(w)}" for p, w in self.weights)

    def __str__(self) -> str:
        return self.spec


def parse_part_guidance(fields: Sequence[str], text: str) -> PartGuidance:
    """``["text=2", "prompt=1.5"]`` (the fields after ``parts:``) as a :class:`PartGuidance`; errors quote ``text``."""
    weights = []
    for f in fields:
        name, eq, value = f.partition("=")
        if not eq:
            raise ValueError(f"guidance {text!r}: every field after 'parts' must be PART=WEIGHT, got {f!r}")
        try:
            weights.append((name.strip(), float(value)))
        except ValueError:
            raise ValueError(f"guidance {text!r}: the weight of part {name!r} must be a number, got {value!r}") from None
    try:
        return PartGuidance(tuple(weights))
    except ValueError as e:
        raise ValueError(f"guidance {text!r}: {e}") from None


def concat_conditions(conds: Sequence[Any]) -> Any:
    """Conditions of equal structure concatenated along the batch dimension (tensors, dicts, lists, tuples)."""
    first = conds[0]
    if isinstance(first, Tensor):
        if first.ndim == 0:
            raise ValueError("condition tensors need a batch dimension, got a 0-dim tensor")
        return torch.cat(list(conds), dim=0)
    if isinstance(first, dict):
        keys = set(first)
        for c in conds[1:]:
            if set(c) != keys:
                raise ValueError(f"part guidance: drop_condition returned conditions with different keys "
                                 f"({sorted(keys)} and {sorted(c)}); it must give every part's key each time")
        return {k: concat_conditions([c[k] for c in conds]) for k in first}
    if isinstance(first, (list, tuple)):
        return type(first)(concat_conditions([c[i] for c in conds]) for i in range(len(first)))
    return first


def _check_net(net: Any, parts: tuple[str, ...]) -> None:
    have = getattr(net, "condition_parts", None)
    if not have or not callable(getattr(net, "drop_condition", None)):
        raise ValueError(f"part guidance ({', '.join(parts)}) needs a net with condition parts (condition_parts and "
                         f"drop_condition); {type(net).__name__} has none: give one weight (classifier-free guidance)")
    unknown = [p for p in parts if p not in have]
    if unknown:
        raise ValueError(f"part guidance names {unknown}, but {type(net).__name__}'s condition parts are "
                         f"{list(have)}")


def part_guided_velocity(net: Callable[..., Tensor], t: Tensor, x: Tensor, cond: Any, guidance: PartGuidance) -> Tensor:
    """``u(c_{<1}) + sum_k w_k [u(c_{<=k}) - u(c_{<k})]`` (module docstring), from one ``(K + 1) B`` forward."""
    from gf.guidance.field import _count_forwards

    parts = guidance.parts
    _check_net(net, parts)
    if cond is None:
        _count_forwards(1)
        return net(t, x, None)
    weights = [w for _, w in guidance.weights]
    if all(w == 1.0 for w in weights):
        _count_forwards(1)
        return net(t, x, cond)
    k = len(parts)
    levels = [net.drop_condition(cond, parts[i:]) for i in range(k)] + [net.drop_condition(cond, ())]
    b = x.shape[0]
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    tt = t.repeat(k + 1) if t.ndim == 1 and t.numel() == b else t.reshape(()) if t.numel() == 1 else t
    _count_forwards(1)
    out = net(tt, x.repeat(k + 1, *([1] * (x.ndim - 1))), concat_conditions(levels)).split(b, dim=0)
    u = out[0]
    for i, w in enumerate(weights):
        u = u + w * (out[i + 1] - out[i])
    return u
