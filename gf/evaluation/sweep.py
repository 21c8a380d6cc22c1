"""Checkpoint loading and guidance sweeps shared by ``gf sample``, the task plugins and the training callbacks.

A sweep samples the same starting noise under each guidance weight (so panels and table rows differ only by ``w``),
in batches, as a :class:`gf.evaluation.SampleSpec` says. The noise is the **root stream** of the spec's seed
(:mod:`gf.seeds`): a generator seeded with ``spec.seed`` drawn in order, in blocks of a fixed number of samples
(:class:`RootNoise`), so sample ``i`` starts from the same noise whatever the batch size, the number of ranks or
the number of samples. A stochastic sampler's injected noise comes from batch ``b``'s own generator,
:func:`gf.seeds.eval_seed` ``(seed, "sampler", b)``, the same for every weight.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch import Tensor

from gf.checkpoint import resolve_checkpoint  # re-exported: gf.evaluation.sweep.resolve_checkpoint
from gf.distributed import DistContext, gather_ordered, split_indices
from gf.evaluation.progress import progress as progress_bar
from gf.sampling.spec import SampleSpec
from gf.nets.embeddings import ClassEmbedding
from gf.guidance.schedules import guidance_label, parse_guidance
from gf.seeds import eval_seed, generator, root_generator

__all__ = ["resolve_checkpoint", "load_module", "default_device", "class_conditions", "SweepResult", "RootNoise",
           "sweep_batches", "sample_sweep", "save_samples"]


def default_device() -> torch.device:
    """The first CUDA device when one is visible, else the CPU (never a hard-coded ``cuda:0``)."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def load_module(ckpt: str | Path, device: torch.device | str | None = None, trust: bool | None = None,
                compile: bool = False):
    """Load a :class:`gf.module.GuidedFlowModule` (or subclass) from ``ckpt`` alone; yields the EMA weights.

    The net is not compiled, even if it was trained with ``compile: true``, unless ``compile`` (compiling costs
    minutes on a CPU and needs a working inductor toolchain). How to sample (precision included) is a
    :class:`gf.evaluation.SampleSpec` passed per call; nothing here changes the module's defaults.

    ``ckpt`` may be a directory: its newest ``last*.ckpt`` is used (see :func:`resolve_checkpoint`). It is read
    with ``weights_only=True`` unless ``trust`` (``None``: ``GF_TRUST_CHECKPOINT``, set by ``--trust-checkpoint``);
    a bad file raises :class:`gf.checkpoint.CheckpointError` with one line.
    """
    from gf.module import GuidedFlowModule

    ckpt = resolve_checkpoint(ckpt)
    device = torch.device(device) if device is not None else default_device()
    module = GuidedFlowModule.load_from_checkpoint(ckpt, map_location=device, trust=trust, compile=compile)
    return module.to(device).eval()


def class_conditions(module) -> int | None:
    """The number of classes of the module's network (from its :class:`ClassEmbedding`), if it has one."""
    for m in module.net.modules():
        if isinstance(m, ClassEmbedding):
            return m.num_classes
    return None


class RootNoise:
    """The starting noise of a sweep: ``noise_std * N(0, I)`` samples of ``shape`` from the root stream of ``seed``.

    Drawn in blocks of ``block`` samples whose sizes are multiples of 16 values (torch's CPU normal generator then
    yields the same values as one draw of the whole), so ``take(start, count)`` is the same whatever the order and
    size of the requests; a rank that samples only some batches still draws the blocks before them (fast next to
    sampling) but holds only the current ones.
    """

    def __init__(self, seed: int, shape: Sequence[int], noise_std: float = 1.0, dtype=torch.float32,
                 block_values: int = 1 << 20) -> None:
        self.shape, self.noise_std, self.dtype = tuple(shape), float(noise_std), dtype
        d = max(1, math.prod(self.shape))
        unit = 16 // math.gcd(d, 16)  # samples per 16-value multiple
        self.block = max(unit, (max(1, block_values // d) // unit) * unit)
        self._gen = root_generator(seed)
        self._next_block = 0
        self._cache: dict[int, Tensor] = {}

    def _block(self, b: int) -> Tensor:
        if b < self._next_block and b not in self._cache:
            raise RuntimeError("RootNoise blocks are drawn in order; a block before the last one was released")
        while self._next_block <= b:
            self._cache[self._next_block] = torch.randn((self.block, *self.shape), generator=self._gen, dtype=self.dtype)
            self._next_block += 1
        return self._cache[b]

    def take(self, start: int, count: int) -> Tensor:
        """The noise of samples ``start .. start + count - 1``; blocks before ``start`` are released."""
        first, last = start // self.block, (start + count - 1) // self.block
        parts = [self._block(b) for b in range(first, last + 1)]
        for b in [k for k in self._cache if k < first]:
            del self._cache[b]
        x = torch.cat(parts) if len(parts) > 1 else parts[0]
        off = start - first * self.block
        out = x[off:off + count]
        return out * self.noise_std if self.noise_std != 1.0 else out.clone()


@dataclass
class SweepResult:
    """Samples ``(W, N, *shape)`` for each guidance weight, the conditions ``(N,)`` and the NFE per weight.

    ``guidance[i]`` is the weight as a number, or a schedule's spec string (:mod:`gf.guidance.schedules`).

    ``nfe[i]`` is the NFE of weight ``i`` per sample: exact for fixed-step solvers; for adaptive ones, whose
    batches can take different numbers of steps, the sample-weighted mean, with every batch's count in
    ``meta["nfe_per_batch"]``, and its network forward passes in ``meta["forwards_per_batch"]`` (CFG's batched
    ``2B`` pass counts one, autoguidance's two nets two). ``meta["spec"]`` holds the spec's fields (of the first
    weight).
    """

    samples: Tensor
    guidance: list[float | str]
    cond: Tensor | None
    nfe: list[float]
    meta: dict[str, Any] = field(default_factory=dict)


def sweep_batches(module, specs: Sequence[SampleSpec], cond: Tensor | None, num_samples: int | None = None,
                  batch_size: int = 1024, dist: DistContext | None = None, progress: bool | str = False,
                  ) -> Iterator[tuple[int, int, list]]:
    """This rank's batches of a sweep: ``(batch index, first sample, [ODESolution per spec])``.

    Every spec of ``specs`` samples the same starting noise (the root stream of ``specs[0].seed`` with its
    ``noise_std``); batch ``b`` (samples ``b * batch_size ...``) goes to rank ``b % world_size``
    (:func:`gf.distributed.split_indices`). ``progress`` shows a bar over specs x batches (a string is its label).
    """
    ctx = dist if dist is not None else DistContext()
    n = cond.shape[0] if cond is not None else num_samples
    if n is None:
        raise ValueError("a sweep needs cond or num_samples")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if not specs:
        raise ValueError("a sweep needs at least one sampling spec")
    seeds = {s.seed for s in specs}
    stds = {s.noise_std for s in specs}
    if len(seeds) > 1 or len(stds) > 1:
        raise ValueError("the specs of one sweep share their starting noise: give them one seed and one noise_std")
    param = next(module.parameters())
    device = param.device
    shape = module.data_shape
    if shape is None:
        raise ValueError("the module does not know its data shape (train it, or set data_shape)")
    noise = RootNoise(specs[0].seed, shape, specs[0].noise_std, dtype=param.dtype)
    starts = list(range(0, n, batch_size))
    mine = split_indices(len(starts), ctx)
    bar = progress_bar(total=len(specs) * len(mine), desc=progress if isinstance(progress, str) else "sampling",
                       unit="batch", enabled=bool(progress) and ctx.is_main)
    try:
        for b in mine:
            i = starts[b]
            m = min(batch_size, n - i)
            c = cond[i : i + m].to(device) if cond is not None else None
            x0 = noise.take(i, m).to(device)
            sols = []
            for spec in specs:
                gen = generator(eval_seed(spec.seed, "sampler", b), device=device)  # stochastic samplers
                sol = module.sample(cond=c, num_samples=None if c is not None else m, x0=x0, generator=gen,
                                    return_solution=True, spec=spec)
                sols.append(sol)
                bar.set_postfix_str(f"w={spec.label}, NFE {sol.nfe}")
                bar.update()
            yield b, i, sols
    finally:
        bar.close()


def sample_sweep(
    module,
    guidance: Sequence,
    cond: Tensor | None,
    num_samples: int | None = None,
    steps: int | None = None,
    solver: str | None = None,
    seed: int | None = None,
    noise_std: float | None = None,
    batch_size: int = 1024,
    progress: bool | str = False,
    dist: DistContext | None = None,
    precision: str | None = None,
    spec: SampleSpec | None = None,
) -> SweepResult | None:
    """Sample the same noise under each guidance weight or schedule, in batches (:func:`sweep_batches`).

    ``spec`` (default: the module's :meth:`~gf.module.GuidedFlowModule.default_spec` with seed 0) says how;
    ``steps``, ``solver``, ``seed``, ``noise_std`` and ``precision`` replace its fields; ``guidance`` lists the
    weights. ``dist`` (:mod:`gf.distributed`) splits the batches across ranks, round-robin; rank 0 gathers them in
    order and returns the whole sweep, equal to one process's, and the other ranks ``None``. Without ``dist`` (the
    default, also inside training) this process samples every batch.
    """
    ctx = dist if dist is not None else DistContext()
    base = module.resolve_spec(spec, steps=steps, solver=solver, seed=seed, noise_std=noise_std, precision=precision)
    specs = [base.replace(guidance=parse_guidance(w)) for w in guidance]
    n = cond.shape[0] if cond is not None else num_samples
    local = [(b, [s.x.cpu() for s in sols], [s.nfe for s in sols], [s.forwards for s in sols])
             for b, _, sols in sweep_batches(module, specs, cond, num_samples, batch_size, ctx, progress)]
    batches = gather_ordered(local, len(range(0, n, batch_size)), ctx)
    if batches is None:
        return None
    out, nfes, per_batch, forwards = [], [], [], []
    for k in range(len(specs)):
        out.append(torch.cat([xs[k] for _, xs, _, _ in batches]))
        counts = [(nfe[k], xs[k].shape[0]) for _, xs, nfe, _ in batches]
        per_batch.append([c for c, _ in counts])
        nfes.append(counts[0][0] if len({c for c, _ in counts}) == 1 else sum(c * m for c, m in counts) / n)
        forwards.append([fw[k] for _, _, _, fw in batches])
    meta = {"steps": base.steps, "solver": base.solver, "seed": base.seed, "noise_std": base.noise_std,
            "precision": base.precision, "nfe_per_batch": per_batch, "forwards_per_batch": forwards,
            "spec": base.fields()}
    return SweepResult(samples=torch.stack(out), guidance=[guidance_label(s.guidance) for s in specs], cond=cond,
                       nfe=nfes, meta=meta)


def save_samples(result: SweepResult, path: str | Path) -> Path:
    """Write a sweep to ``.pt`` (torch) or ``.npz`` (numpy), with guidance, conditions, NFE and metadata."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "samples": result.samples,
        # numbers; NaN for a schedule, whose spec is in meta["guidance"]
        "guidance": torch.tensor([w if isinstance(w, float) else float("nan") for w in result.guidance]),
        "nfe": torch.tensor(result.nfe),
        "cond": result.cond if result.cond is not None else torch.empty(0),
    }
    meta = {**result.meta, "guidance": list(result.guidance)}
    if path.suffix == ".pt":
        torch.save({**payload, "meta": meta}, path)
    elif path.suffix == ".npz":
        np.savez(path, **{k: v.numpy() for k, v in payload.items()}, meta=json.dumps(meta))
    else:
        raise ValueError(f"samples file must end in .pt or .npz, got {path}")
    return path
