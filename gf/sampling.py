"""Checkpoint loading and guidance sweeps shared by ``gf sample`` and task plugins."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from gf.checkpoint import resolve_checkpoint  # re-exported: gf.sampling.resolve_checkpoint
from gf.distributed import DistContext, gather_ordered, split_indices
from gf.nets.embeddings import ClassEmbedding
from gf.precision import check_precision
from gf.schedules import guidance_label, parse_guidance

__all__ = ["resolve_checkpoint", "load_module", "default_device", "class_conditions", "SweepResult", "sample_sweep",
           "batch_seed", "save_samples"]


def default_device() -> torch.device:
    """The first CUDA device when one is visible, else the CPU (never a hard-coded ``cuda:0``)."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def load_module(ckpt: str | Path, device: torch.device | str | None = None, trust: bool | None = None,
                precision: str | None = None, compile: bool = False):
    """Load a :class:`gf.module.GuidedFlowModule` (or subclass) from ``ckpt`` alone; yields the EMA weights.

    ``precision`` (``"32"``, ``"bf16"``) replaces the checkpoint's ``sample_precision`` (:mod:`gf.precision`).
    The net is not compiled, even if it was trained with ``compile: true``, unless ``compile`` (compiling costs
    minutes on a CPU and needs a working inductor toolchain).

    ``ckpt`` may be a directory: its newest ``last*.ckpt`` is used (see :func:`resolve_checkpoint`). It is read
    with ``weights_only=True`` unless ``trust`` (``None``: ``GF_TRUST_CHECKPOINT``, set by ``--trust-checkpoint``);
    a bad file raises :class:`gf.checkpoint.CheckpointError` with one line.
    """
    from gf.module import GuidedFlowModule

    ckpt = resolve_checkpoint(ckpt)
    device = torch.device(device) if device is not None else default_device()
    module = GuidedFlowModule.load_from_checkpoint(ckpt, map_location=device, trust=trust, compile=compile)
    if precision is not None:
        module.sample_precision = check_precision(precision)
    return module.to(device).eval()


def class_conditions(module) -> int | None:
    """The number of classes of the module's network (from its :class:`ClassEmbedding`), if it has one."""
    for m in module.net.modules():
        if isinstance(m, ClassEmbedding):
            return m.num_classes
    return None


@dataclass
class SweepResult:
    """Samples ``(W, N, *shape)`` for each guidance weight, the conditions ``(N,)`` and the NFE per weight.

    ``guidance[i]`` is the weight as a number, or a schedule's spec string (:mod:`gf.schedules`).

    ``nfe[i]`` is the NFE of weight ``i`` per sample: exact for fixed-step solvers; for adaptive ones, whose
    batches can take different numbers of steps, the sample-weighted mean, with every batch's count in
    ``meta["nfe_per_batch"]``.
    """

    samples: Tensor
    guidance: list[float | str]
    cond: Tensor | None
    nfe: list[float]
    meta: dict[str, Any] = field(default_factory=dict)


def batch_seed(seed: int, batch: int) -> int:
    """The seed of batch ``batch``'s generator for stochastic samplers (DDPM): a function of the seed and the
    batch index only, the same for every guidance weight, so that a batch samples the same whichever rank (or
    loop order) computes it. Batch 0 keeps ``seed + 1``, the seed of earlier versions' single generator."""
    return int(seed) + 1 + 1_000_003 * int(batch)


def sample_sweep(
    module,
    guidance: Sequence,
    cond: Tensor | None,
    num_samples: int | None = None,
    steps: int | None = None,
    solver: str | None = None,
    seed: int = 0,
    noise_std: float = 1.0,
    batch_size: int = 1024,
    progress: bool | str = False,
    dist: DistContext | None = None,
    precision: str | None = None,
) -> SweepResult | None:
    """Sample the same noise under each guidance weight or schedule (so panels differ only by ``w``), in batches.

    ``progress`` shows a tqdm bar over weights x batches on stderr (a string is its label). ``precision``
    (``"32"``, ``"bf16"``; default: the module's ``sample_precision``) is passed to ``module.sample``.

    ``dist`` (:mod:`gf.distributed`) splits the batches across ranks, round-robin: every rank draws the same
    starting noise of all ``n`` samples, samples its batches (each with its own generator, :func:`batch_seed`)
    and rank 0 gathers them in order; it returns the whole sweep, equal to one process's, and the other ranks
    ``None``. Without ``dist`` (the default, also inside training) this process samples every batch.
    """
    ctx = dist if dist is not None else DistContext()
    n = cond.shape[0] if cond is not None else num_samples
    if n is None:
        raise ValueError("sample_sweep needs cond or num_samples")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    param = next(module.parameters())
    device = param.device
    shape = module.data_shape
    if shape is None:
        raise ValueError("the module does not know its data shape (train it, or set data_shape)")
    g = torch.Generator(device="cpu").manual_seed(seed)
    x0 = noise_std * torch.randn((n, *shape), generator=g, dtype=param.dtype)
    guidance = [parse_guidance(w) for w in guidance]
    starts = list(range(0, n, batch_size))
    mine = split_indices(len(starts), ctx)
    bar = tqdm(total=len(guidance) * len(mine), desc=progress if isinstance(progress, str) else "sampling",
               unit="batch", disable=not progress or not ctx.is_main, file=sys.stderr, leave=False)
    local = []  # per batch of this rank: (samples per weight, NFE per weight)
    for b in mine:
        i = starts[b]
        c = cond[i : i + batch_size].to(device) if cond is not None else None
        xs, batch_nfe = [], []
        for w in guidance:
            gen = torch.Generator(device=device).manual_seed(batch_seed(seed, b))  # for stochastic samplers (DDPM)
            sol = module.sample(
                cond=c, guidance=w, steps=steps, solver=solver, x0=x0[i : i + batch_size].to(device),
                generator=gen, return_solution=True, precision=precision,
            )
            xs.append(sol.x.cpu())
            batch_nfe.append(sol.nfe)
            bar.set_postfix_str(f"w={guidance_label(w)}, NFE {sol.nfe}")
            bar.update()
        local.append((xs, batch_nfe))
    bar.close()
    batches = gather_ordered(local, len(starts), ctx)
    if batches is None:
        return None
    out, nfes, per_batch = [], [], []
    for k in range(len(guidance)):
        out.append(torch.cat([xs[k] for xs, _ in batches]))
        counts = [(batch_nfe[k], xs[k].shape[0]) for xs, batch_nfe in batches]
        per_batch.append([c for c, _ in counts])
        nfe_values = {c for c, _ in counts}
        nfes.append(counts[0][0] if len(nfe_values) == 1 else sum(c * m for c, m in counts) / n)
    meta = {
        "steps": steps if steps is not None else module.sample_steps,
        "solver": solver if solver is not None else module.sample_solver,
        "seed": seed,
        "noise_std": noise_std,
        "precision": precision if precision is not None else module.sample_precision,
        "nfe_per_batch": per_batch,
    }
    return SweepResult(samples=torch.stack(out), guidance=[guidance_label(w) for w in guidance], cond=cond, nfe=nfes, meta=meta)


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
