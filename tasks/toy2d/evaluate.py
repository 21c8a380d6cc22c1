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

import torch

from datamodules.toy2d import GaussianMixture2D
from gf.distributed import current
from gf.evaluation import (ResultTable, add_eval_arguments, add_sampler_arguments, datamodule_from_checkpoint,
                           default_out, provenance, sampling_specs)
from gf.evaluation.spec import noise_fields
from gf.results import format_table
from gf.sampling import load_module, resolve_checkpoint, sample_sweep
from gf.tasks import Task


def mixture_of(ckpt, args) -> GaussianMixture2D:
    """The data mixture: ``--num-components/--radius/--std`` when given, else the checkpoint's DataModule's."""
    if args.num_components is not None:
        return GaussianMixture2D(args.num_components, args.radius or 1.0, args.std or 0.35)
    dm = datamodule_from_checkpoint(ckpt)
    if not isinstance(getattr(dm, "mixture", None), GaussianMixture2D):
        raise ValueError(f"{ckpt}: its DataModule {type(dm).__name__} has no Gaussian mixture; pass --num-components, "
                         "--radius and --std")
    return dm.mixture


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
        add_eval_arguments(parser)
        add_sampler_arguments(parser, guidance_default=[1.0, 2.0, 3.0, 4.0], budgets="steps,nfe",
                              guidance_help="; default 1,2,3,4")
        parser.add_argument("--num-samples", type=int, default=2000, help="samples per component (default 2000)")
        parser.add_argument("--num-components", type=int, default=None, help="the mixture (default: the checkpoint's)")
        parser.add_argument("--radius", type=float, default=None)
        parser.add_argument("--std", type=float, default=None)

    def run(self, args: argparse.Namespace) -> list[dict]:
        ckpt = resolve_checkpoint(args.ckpt)
        mixture = mixture_of(ckpt, args)
        ctx = current()  # under torchrun the sampling batches are split across the ranks; rank 0 scores and writes
        module = load_module(ckpt, device=ctx.resolve_device(args.device))
        prov = provenance(module, ckpt)
        table = ResultTable(default_out(ckpt, "toy2d", args.out), resume=args.resume, ctx=ctx)
        y = torch.arange(mixture.num_components).repeat_interleave(args.num_samples)
        cell = {"task": "toy2d", "num_samples": int(y.numel()), "mixture": [mixture.num_components, mixture.radius,
                                                                             mixture.std]}
        for base in sampling_specs(args, module, announce=ctx.is_main):
            specs = [base.replace(guidance=w) for w in args.guidance]
            keys = [table.key(prov, s, **cell, **noise_fields(specs, 1024, ctx.resolve_device(args.device)))
                    for s in specs]
            cached = table.lookup_all(keys)
            if cached is not None:
                table.add_reused(cached)
                continue
            res = sample_sweep(module, args.guidance, y, spec=base, dist=ctx,
                               progress=False if args.no_progress else base.describe())
            if res is None:
                continue
            for i, spec in enumerate(specs):
                table.add({"nfe": res.nfe[i], **spec.fields(), **cell, **score(mixture, res.samples[i], y), **prov},
                          key=keys[i])
        rows = table.rows
        if ctx.is_main and rows:
            print(format_table(rows, ["guidance", "solver", "steps", "nfe", "temperature", "class_agreement",
                                      "cond_log_lik", "mean_dist", "reused"]))
        return rows
