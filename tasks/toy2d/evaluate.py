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
from gf.evaluation.data import datamodule_from_checkpoint
from gf.evaluation.task import Cell, EvaluationTask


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


class Toy2DTask(EvaluationTask):
    description = "Score toy2d samples against the true Gaussian mixture (class agreement, log-likelihood)."
    guidance_default = [1.0, 2.0, 3.0, 4.0]
    guidance_help = "; default 1,2,3,4"
    batch_size_default = 1024
    columns = ["guidance", "solver", "steps", "nfe", "temperature", "class_agreement", "cond_log_lik", "mean_dist",
               "reused"]

    @classmethod
    def add_task_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--num-samples", type=int, default=2000, help="samples per component (default 2000)")
        parser.add_argument("--num-components", type=int, default=None, help="the mixture (default: the checkpoint's)")
        parser.add_argument("--radius", type=float, default=None)
        parser.add_argument("--std", type=float, default=None)

    def cells(self):
        self.mixture = m = mixture_of(self.ckpt, self.args)
        self.labels = torch.arange(m.num_components).repeat_interleave(self.args.num_samples)
        for specs in self.sweeps():  # every weight from the same noise
            yield Cell(specs, {"num_samples": int(self.labels.numel()), "mixture": [m.num_components, m.radius, m.std]})

    def measure(self, cell: Cell) -> list[dict] | None:
        res = self.sweep(cell, self.labels)
        if res is None:
            return None
        fw = res.meta["forwards_per_batch"]
        return [{"nfe": res.nfe[i], "net_forwards": sum(fw[i]), **score(self.mixture, res.samples[i], self.labels)}
                for i in range(len(cell.specs))]
