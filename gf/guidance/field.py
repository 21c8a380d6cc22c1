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
field counts as one function evaluation (see :mod:`gf.sampling.ode`).

Batched or two passes (``batched=``). One ``2B`` forward is not always the faster way to get both fields: on
a CPU, once a ``B`` forward is big enough to keep the cores busy, the ``2B`` activations stop fitting the caches
and two ``B`` forwards win (``bench/guidance_forward.py``). ``batched=True`` stacks, ``False`` makes two passes
(conditional, then null with an all-true ``null_mask``: the same field), ``"auto"`` (the default) picks per call
with :func:`choose_batched`: **always batched on an accelerator**; on a CPU batched while one ``B`` forward costs
at most :data:`CPU_BATCHED_MAX_FLOPS` (``8e9``) floating-point operations, two passes above. The net's cost per
sample (the FLOPs of its linear and convolution layers, counted by forward hooks) is taken from its first batched
forward at each sample shape and dtype, so the rule costs no extra forward. The CPU crossover depends on the net;
the threshold fits the shipped U-Nets and transformer (a wide MLP on 2-D points crosses over earlier, at a few
hundred samples, where both paths take milliseconds). Set the default for a process with ``GF_CFG_BATCHED=auto|1|0`` (and the threshold
with ``GF_CFG_BATCHED_MAX_FLOPS``), or for a block with :func:`guidance_batching`.
"""

from __future__ import annotations

import contextlib
import inspect
import os
import weakref
from typing import Any, Callable, Iterator

import torch
from torch import Tensor, nn

from gf.guidance.auto import Autoguided, autoguided_velocity
from gf.guidance.parts import PartGuidance, concat_conditions, part_guided_velocity
from gf.guidance.schedules import GuidanceSchedule, weight_at

__all__ = [
    "sample_null_mask",
    "accepts_null_mask",
    "call_net",
    "index_condition",
    "guided_velocity",
    "GuidedField",
    "choose_batched",
    "guidance_batching",
    "CPU_BATCHED_MAX_FLOPS",
    "stack_conditions",
    "batch_size_of",
    "from_diffusers_scale",
    "to_diffusers_scale",
    "from_meta_cfg_scale",
    "to_meta_cfg_scale",
    "counting_forwards",
]

# the open counters of :func:`counting_forwards` (a list each: one int, the network forward passes so far)
_FORWARD_COUNTERS: list[list[int]] = []


@contextlib.contextmanager
def counting_forwards() -> Iterator[list[int]]:
    """Count the network forward passes of the guided fields evaluated in the block: ``with counting_forwards() as
    n: ...; n[0]``. A batched CFG evaluation (one ``2B`` pass) counts 1, two ``B`` passes 2, a lone conditional or
    null pass 1, autoguidance's model and guide 2 (:mod:`gf.guidance.auto`). Blocks nest; each counts its own."""
    counter = [0]
    _FORWARD_COUNTERS.append(counter)
    try:
        yield counter
    finally:
        _FORWARD_COUNTERS.remove(counter)


def _count_forwards(n: int) -> None:
    for counter in _FORWARD_COUNTERS:
        counter[0] += n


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
    return concat_conditions([cond, cond])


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


def _parse_batched(value: Any) -> bool | str:
    if isinstance(value, bool) or value == "auto":
        return value
    text = str(value).strip().lower()
    if text in ("auto", ""):
        return "auto"
    if text in ("1", "true", "yes", "on", "batched"):
        return True
    if text in ("0", "false", "no", "off", "split", "two_pass"):
        return False
    raise ValueError(f"batched must be True, False or 'auto' (GF_CFG_BATCHED=auto|1|0), got {value!r}")


#: the ``batched`` mode used when a call gives none: ``GF_CFG_BATCHED`` (auto|1|0), default ``"auto"``
_BATCHED_DEFAULT: bool | str = _parse_batched(os.environ.get("GF_CFG_BATCHED", "auto"))
#: the CPU threshold of the ``"auto"`` rule: FLOPs of one ``B`` forward above which two passes beat one ``2B`` forward
#: (measured on the shipped CPU nets at 1 thread: the crossovers lay between 4e9 and 1.2e10; bench/README.md)
CPU_BATCHED_MAX_FLOPS: float = float(os.environ.get("GF_CFG_BATCHED_MAX_FLOPS", 8e9))


@contextlib.contextmanager
def guidance_batching(mode: bool | str) -> Iterator[None]:
    """Within the block, guided fields that get no ``batched=`` use ``mode`` (``True``, ``False`` or ``"auto"``)."""
    global _BATCHED_DEFAULT
    old, _BATCHED_DEFAULT = _BATCHED_DEFAULT, _parse_batched(mode)
    try:
        yield
    finally:
        _BATCHED_DEFAULT = old


def choose_batched(device_type: str, batch: int, flops_per_sample: float | None,
                   max_flops: float | None = None) -> bool:
    """The ``"auto"`` rule: one ``2B`` forward (``True``) or two ``B`` forwards (``False``) for a guided field.

    Always batched off the CPU (an accelerator is launch-bound at the batch sizes of sampling, and one launch
    sequence beats two). On the CPU batched while ``batch * flops_per_sample <= max_flops``
    (:data:`CPU_BATCHED_MAX_FLOPS` when ``None``); unknown cost (``None``) is batched.
    """
    if device_type != "cpu" or flops_per_sample is None:
        return True
    limit = CPU_BATCHED_MAX_FLOPS if max_flops is None else float(max_flops)
    return batch * float(flops_per_sample) <= limit


# net -> {(sample shape, dtype): FLOPs per sample of one forward}; counted at the first batched forward
_FLOPS: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()
_FLOPS_MAX_SHAPES = 64


def _flops_cache(net: Any) -> dict | None:
    try:
        return _FLOPS.setdefault(net, {})
    except TypeError:  # not weak-referenceable: no cost estimate, always batched
        return None


def _layer_flops(module: nn.Module, output: Any) -> int:
    """FLOPs (2 per multiply-add) of a linear or convolution layer's forward, from its output's size."""
    if not isinstance(output, Tensor):
        return 0
    if isinstance(module, nn.Linear):
        return 2 * module.in_features * output.numel()
    if isinstance(module, nn.modules.conv._ConvNd):
        k = module.in_channels // module.groups
        for s in module.kernel_size:
            k *= s
        return 2 * k * output.numel()
    return 0


def _counted_call(fn: Callable[[], Tensor]) -> tuple[Tensor, float | None]:
    """``fn()`` with the FLOPs of the linear and convolution layers it runs counted (forward hooks; attention
    products and elementwise work are not counted). ``None`` when nothing could be counted."""
    total = [0]

    def hook(module, args, output):
        total[0] += _layer_flops(module, output)

    handle = nn.modules.module.register_module_forward_hook(hook)
    try:
        out = fn()
    finally:
        handle.remove()
    return out, (float(total[0]) if total[0] > 0 else None)


def _use_batched(net: Any, x: Tensor, batched: bool | str | None) -> tuple[bool, dict | None, tuple | None]:
    """``(batched?, cost cache, key)``; a returned cache means: count this (batched) forward into ``cache[key]``."""
    mode = _BATCHED_DEFAULT if batched is None else _parse_batched(batched)
    if mode != "auto":
        return bool(mode), None, None
    if x.device.type != "cpu":
        return True, None, None
    cache = _flops_cache(net)
    if cache is None:
        return True, None, None
    key = (tuple(x.shape[1:]), x.dtype)
    if key not in cache:
        if len(cache) >= _FLOPS_MAX_SHAPES:
            cache.clear()
        return True, cache, key
    return choose_batched("cpu", x.shape[0], cache[key]), None, None


def _mix(u_cond: Tensor, u_null: Tensor, w: Tensor | float) -> Tensor:
    """``u_null + w (u_cond - u_null)`` as one ``lerp`` (one kernel instead of three)."""
    return torch.lerp(u_null, u_cond, w)


_NULL_MASKS: dict[tuple[int, torch.device], Tensor] = {}


def _null_mask(b: int, device: torch.device) -> Tensor:
    """The ``2B`` null mask of a stacked batch (``False`` x B, then ``True`` x B), built once per size and device.

    Nets read it and never write it (the contract of :mod:`gf.nets.base`), so one tensor serves every call. It is
    built outside inference mode (sampling runs in it), so that a later call with autograd on can save it for backward.
    """
    key = (b, torch.device(device))
    mask = _NULL_MASKS.get(key)
    if mask is None:
        if len(_NULL_MASKS) >= 64:
            _NULL_MASKS.clear()
        with torch.inference_mode(False):
            mask = torch.zeros(2 * b, dtype=torch.bool, device=device)
            mask[b:] = True
        _NULL_MASKS[key] = mask
    return mask


def _two_pass(net: Callable[..., Tensor], t: Tensor, x: Tensor, cond: Any, w: Tensor | float) -> Tensor:
    """The guided field from a conditional and a null forward of ``B`` samples each."""
    _count_forwards(2)
    if accepts_null_mask(net):  # the null pass keeps the condition's structure (e.g. padding masks)
        u_null = net(t, x, cond, null_mask=torch.ones(x.shape[0], dtype=torch.bool, device=x.device))
    else:
        u_null = net(t, x, None)
    return _mix(net(t, x, cond), u_null, w)


def guided_velocity(
    net: Callable[..., Tensor], t: Tensor, x: Tensor, cond: Any, guidance: float | Tensor | GuidanceSchedule = 1.0,
    batched: bool | str | None = None,
) -> Tensor:
    """The guided field ``(1 - w) u(t, x, null) + w u(t, x, cond)`` with ``w = guidance`` (``w = 1``: unguided).

    ``t`` is a scalar or ``(B,)`` tensor; ``guidance`` a float, a per-sample ``(B,)`` tensor or a
    :class:`gf.guidance.schedules.GuidanceSchedule` ``w(t)``, evaluated at ``t``. With a scalar ``w = 1`` only the
    conditional field is evaluated, with ``w = 0`` (or ``cond=None``) only the null one; otherwise both, from a
    single forward pass on ``2B`` stacked samples (``batched=True``), from two passes of ``B`` (``False``), or as
    :func:`choose_batched` decides (``"auto"``; ``None``: the process default, see the module docstring).

    ``guidance`` an :class:`gf.guidance.auto.Autoguided` (a weight and a guide net) gives autoguidance instead,
    ``(1 - w) guide(x | y) + w u(x | y)`` (:func:`gf.guidance.auto.autoguided_velocity`); a
    :class:`gf.guidance.parts.PartGuidance` one weight per condition part (:func:`gf.guidance.parts.part_guided_velocity`).
    """
    if isinstance(guidance, Autoguided):
        return autoguided_velocity(net, guidance.guide, t, x, cond, guidance.weight)
    if isinstance(guidance, PartGuidance):
        return part_guided_velocity(net, t, x, cond, guidance)
    guidance = weight_at(guidance, t)
    scalar_w = not (isinstance(guidance, Tensor) and guidance.ndim > 0)
    if cond is None or (scalar_w and float(guidance) == 0.0):
        _count_forwards(1)
        return net(t, x, None)
    if scalar_w and float(guidance) == 1.0:
        _count_forwards(1)
        return net(t, x, cond)
    b = x.shape[0]
    w = _as_weight(guidance, x)
    if not accepts_null_mask(net):  # a plain net(t, x, cond): two passes, still one evaluation of the field
        _count_forwards(2)
        u_null = net(t, x, None)
        return u_null + w * (net(t, x, cond) - u_null)
    use_batched, cache, key = _use_batched(net, x, batched)
    if not use_batched:
        return _two_pass(net, t, x, cond, w)
    return _batched_guided(net, t, x, stack_conditions(cond), _null_mask(b, x.device), w, cache, key)


def _batched_guided(net, t, x: Tensor, cond2: Any, null_mask: Tensor, w: Tensor, cache, key) -> Tensor:
    """One ``2B`` forward (``cond2``: the condition stacked twice, ``null_mask``: the null half) mixed with ``w``;
    records the forward's FLOPs per sample in ``cache[key]`` when a cache is given (the ``batched="auto"`` rule)."""
    b = x.shape[0]
    _count_forwards(1)
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    if t.ndim == 1 and t.numel() == 1 and b != 1:
        t = t.reshape(())
    t2 = torch.cat([t, t], dim=0) if t.ndim == 1 else t
    x2 = torch.cat([x, x], dim=0)
    if cache is None:
        out = net(t2, x2, cond2, null_mask=null_mask)
    else:
        out, flops = _counted_call(lambda: net(t2, x2, cond2, null_mask=null_mask))
        cache[key] = None if flops is None else flops / (2 * b)
    return _mix(out[:b], out[b:], w)


class GuidedField:
    """The guided field of one solve, ``field(t, x) = guided_velocity(net, t, x, cond, guidance, batched)``, with
    the part that does not change from one evaluation to the next (the stacked ``2B`` condition: one
    concatenation per tensor of the condition, per evaluation, in :func:`guided_velocity`) built once. A drop-in for ``lambda t, x: guided_velocity(...)`` in
    :func:`gf.sampling.ode.odeint` (``bench/sampler_overhead.py`` measures the two side by side).
    """

    def __init__(self, net: Callable[..., Tensor], cond: Any, guidance: float | Tensor | GuidanceSchedule = 1.0,
                 batched: bool | str | None = None) -> None:
        self.net, self.cond, self.guidance, self.batched = net, cond, guidance, batched
        self._stacked: tuple[int, Any, Tensor] | None = None

    def _stack(self, b: int, device: torch.device) -> tuple[Any, Tensor]:
        if self._stacked is None or self._stacked[0] != b or self._stacked[2].device != device:
            self._stacked = (b, stack_conditions(self.cond), _null_mask(b, device))
        return self._stacked[1], self._stacked[2]

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        net, cond = self.net, self.cond
        if isinstance(self.guidance, Autoguided):
            return autoguided_velocity(net, self.guidance.guide, t, x, cond, self.guidance.weight)
        if isinstance(self.guidance, PartGuidance):
            return part_guided_velocity(net, t, x, cond, self.guidance)
        guidance = weight_at(self.guidance, t)
        scalar_w = not (isinstance(guidance, Tensor) and guidance.ndim > 0)
        if cond is None or (scalar_w and float(guidance) == 0.0):
            _count_forwards(1)
            return net(t, x, None)
        if scalar_w and float(guidance) == 1.0:
            _count_forwards(1)
            return net(t, x, cond)
        if not accepts_null_mask(net):
            return guided_velocity(net, t, x, cond, guidance, self.batched)
        b = x.shape[0]
        w = _as_weight(guidance, x)
        use_batched, cache, key = _use_batched(net, x, self.batched)
        if not use_batched:
            return _two_pass(net, t, x, cond, w)
        cond2, null_mask = self._stack(b, x.device)
        return _batched_guided(net, t, x, cond2, null_mask, w, cache, key)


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
