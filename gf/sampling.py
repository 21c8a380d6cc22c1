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

from gf.nets.embeddings import ClassEmbedding
from gf.schedules import guidance_label, parse_guidance

__all__ = ["resolve_checkpoint", "load_module", "default_device", "class_conditions", "SweepResult", "sample_sweep", "save_samples"]


def default_device() -> torch.device:
    """The first CUDA device when one is visible, else the CPU (never a hard-coded ``cuda:0``)."""
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def resolve_checkpoint(path: str | Path) -> Path:
    """``path`` itself for a file; for a directory its newest ``last*.ckpt`` (else newest ``*.ckpt``).

    A run directory (``trainer.default_root_dir``) with no checkpoint of its own resolves through its ``checkpoints/``.
    """
    path = Path(path)
    if path.is_file():
        return path
    if path.is_dir() and not any(path.glob("*.ckpt")) and (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if path.is_dir():
        for pattern in ("last*.ckpt", "*.ckpt"):
            found = sorted(path.glob(pattern), key=lambda p: p.stat().st_mtime)
            if found:
                return found[-1]
        raise FileNotFoundError(f"no .ckpt file in directory {path}")
    raise FileNotFoundError(f"checkpoint not found: {path}")


def load_module(ckpt: str | Path, device: torch.device | str | None = None):
    """Load a :class:`gf.module.GuidedFlowModule` (or subclass) from ``ckpt`` alone; yields the EMA weights.

    ``ckpt`` may be a directory: its newest ``last*.ckpt`` is used (see :func:`resolve_checkpoint`).
    """
    from gf.module import GuidedFlowModule

    ckpt = resolve_checkpoint(ckpt)
    device = torch.device(device) if device is not None else default_device()
    module = GuidedFlowModule.load_from_checkpoint(ckpt, map_location=device)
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
) -> SweepResult:
    """Sample the same noise under each guidance weight or schedule (so panels differ only by ``w``), in batches.

    ``progress`` shows a tqdm bar over weights x batches on stderr (a string is its label).
    """
    n = cond.shape[0] if cond is not None else num_samples
    if n is None:
        raise ValueError("sample_sweep needs cond or num_samples")
    param = next(module.parameters())
    device = param.device
    shape = module.data_shape
    if shape is None:
        raise ValueError("the module does not know its data shape (train it, or set data_shape)")
    g = torch.Generator(device="cpu").manual_seed(seed)
    x0 = noise_std * torch.randn((n, *shape), generator=g, dtype=param.dtype)
    out, nfes, per_batch = [], [], []
    guidance = [parse_guidance(w) for w in guidance]
    bar = tqdm(total=len(guidance) * -(-n // batch_size), desc=progress if isinstance(progress, str) else "sampling",
               unit="batch", disable=not progress, file=sys.stderr, leave=False)
    for w in guidance:
        chunks, counts = [], []
        gen = torch.Generator(device=device).manual_seed(seed + 1)  # for stochastic samplers (DDPM)
        for i in range(0, n, batch_size):
            c = cond[i : i + batch_size].to(device) if cond is not None else None
            sol = module.sample(
                cond=c, guidance=w, steps=steps, solver=solver, x0=x0[i : i + batch_size].to(device),
                generator=gen, return_solution=True,
            )
            chunks.append(sol.x.cpu())
            counts.append((sol.nfe, sol.x.shape[0]))
            bar.set_postfix_str(f"w={guidance_label(w)}, NFE {sol.nfe}")
            bar.update()
        out.append(torch.cat(chunks))
        per_batch.append([c for c, _ in counts])
        nfe_values = {c for c, _ in counts}
        nfes.append(counts[0][0] if len(nfe_values) == 1 else sum(c * k for c, k in counts) / n)
    bar.close()
    meta = {
        "steps": steps if steps is not None else module.sample_steps,
        "solver": solver if solver is not None else module.sample_solver,
        "seed": seed,
        "noise_std": noise_std,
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
