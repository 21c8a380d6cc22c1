"""``gf evaluate --task toy2d``: score samples of a toy2d checkpoint against the true mixture.

For every guidance weight ``w`` and step count, samples are drawn for each component ``y`` and scored with
the known densities of :class:`datamodules.toy2d.GaussianMixture2D`:

* ``class_agreement``: fraction of samples whose Bayes class ``argmax_k q(k | x)`` equals ``y``, which
  guidance is expected to raise;
* ``cond_log_lik``: mean ``log q(x | y)`` of the samples under their own component;
* ``mean_dist``: mean distance of the per-class sample mean from ``mu_y`` (guidance pushes it outwards).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from datamodules.toy2d import GaussianMixture2D
from gf.checkpoint import read_checkpoint
from gf.distributed import current
from gf.parsing import guidance_list, int_list
from gf.results import format_table, write_table
from gf.sampling import load_module, resolve_checkpoint, sample_sweep
from gf.tasks import Task


def mixture_from_checkpoint(ckpt: str | Path) -> GaussianMixture2D:
    """Rebuild the data mixture from the datamodule hyper-parameters stored in the checkpoint."""
    state = read_checkpoint(ckpt, map_location="cpu", mmap=True)
    hp = state.get("datamodule_hyper_parameters")
    if not hp:
        raise KeyError(f"{ckpt}: no 'datamodule_hyper_parameters'; pass --radius/--std/--num-components explicitly")
    return GaussianMixture2D(hp["num_components"], hp["radius"], hp["std"])


def score(mixture: GaussianMixture2D, x: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
    logp = mixture.component_log_prob(x)
    agree = (logp.argmax(dim=1) == y).double().mean()
    own = logp.gather(1, y[:, None]).mean()
    dists = [
        float(torch.linalg.norm(x[y == k].double().mean(0) - mixture.means[k]))
        for k in range(mixture.num_components)
        if (y == k).any()
    ]
    return {"class_agreement": float(agree), "cond_log_lik": float(own), "mean_dist": sum(dists) / len(dists)}


class Toy2DTask(Task):
    description = "Score toy2d samples against the true Gaussian mixture (class agreement, log-likelihood)."

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--ckpt", required=True)
        parser.add_argument("--guidance", type=guidance_list, default=[1.0, 2.0, 3.0, 4.0],
                            help="weights w (1: unguided) and/or schedules such as interval:3:0.2:0.8 (gf.schedules)")
        parser.add_argument("--steps", type=int_list, default=[20])
        parser.add_argument("--solver", default="midpoint")
        parser.add_argument("--num-samples", type=int, default=2000, help="samples per component")
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--device", default=None)
        parser.add_argument("--num-components", type=int, default=None)
        parser.add_argument("--radius", type=float, default=None)
        parser.add_argument("--std", type=float, default=None)
        parser.add_argument("--out", default="results/toy2d_eval", help="output prefix (.csv, .json)")

    def run(self, args: argparse.Namespace) -> list[dict]:
        args.ckpt = resolve_checkpoint(args.ckpt)
        if args.num_components is not None:
            mixture = GaussianMixture2D(args.num_components, args.radius or 1.0, args.std or 0.35)
        else:
            mixture = mixture_from_checkpoint(args.ckpt)
        ctx = current()  # under torchrun the sampling batches are split across the ranks; rank 0 scores and writes
        module = load_module(args.ckpt, device=ctx.resolve_device(args.device))
        y = torch.arange(mixture.num_components).repeat_interleave(args.num_samples)
        rows = []
        for steps in args.steps:
            res = sample_sweep(module, args.guidance, y, steps=steps, solver=args.solver, seed=args.seed,
                               progress=f"{steps} steps", dist=ctx)
            if res is None:
                continue
            for i, w in enumerate(res.guidance):
                rows.append({
                    "guidance": w, "steps": steps, "solver": res.meta["solver"], "nfe": res.nfe[i],
                    "num_samples": int(y.numel()), "seed": args.seed, "checkpoint": str(args.ckpt),
                    **score(mixture, res.samples[i], y),
                })
        if ctx.is_main:
            write_table(rows, args.out)
            print(format_table(rows, ["guidance", "steps", "nfe", "class_agreement", "cond_log_lik", "mean_dist"]))
        return rows
