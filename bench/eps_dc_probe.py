"""Probe a DiffusionModule's noise prediction for the per-image-mean (DC) defect of the first MNIST baseline.

On validation digits, for each time ``t``: the RMS of the eps error, the RMS of its per-image mean (the
DC part), the RMS of the true noise's own per-image mean (what a net that predicts no DC at all would
miss), and the resulting background offset of ``x1_hat = (x - sigma eps_hat) / alpha`` (DC error x
sigma / alpha). A net that carries the DC has a DC error well below the true noise's DC.

    python bench/eps_dc_probe.py --ckpt runs/mnist_ddpm/checkpoints/step=1000.ckpt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gf.evaluation.table import format_table, write_table  # noqa: E402
from gf.evaluation.sweep import load_module  # noqa: E402


@torch.no_grad()
def probe(module, x1: torch.Tensor, y: torch.Tensor, times, seed: int = 0) -> list[dict]:
    rows = []
    g = torch.Generator().manual_seed(seed)
    eps = torch.randn(x1.shape, generator=g)
    for t in times:
        c = module.scheduler(torch.tensor(float(t)))
        xt = c.alpha_t * x1 + c.sigma_t * eps
        eps_hat = module.guided_epsilon(torch.full((x1.shape[0],), float(t)), xt, y, 1.0)
        err = eps_hat - eps
        dc = err.mean(dim=(1, 2, 3))
        rows.append({
            "t": float(t), "alpha": float(c.alpha_t), "err_rms": float(err.pow(2).mean().sqrt()),
            "dc_err_rms": float(dc.pow(2).mean().sqrt()),
            "true_dc_rms": float(eps.mean(dim=(1, 2, 3)).pow(2).mean().sqrt()),
            "x1_offset_rms": float((dc * c.sigma_t / c.alpha_t).pow(2).mean().sqrt()),
        })
    return rows


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="DiffusionModule checkpoint(s), comma-separated")
    p.add_argument("--num", type=int, default=256, help="validation digits")
    p.add_argument("--times", default="0,0.05,0.1,0.3,0.5")
    p.add_argument("--out", default=str(ROOT / "results/image/eps_dc_probe"))
    args = p.parse_args(argv)
    from datamodules.images import MNISTDataModule

    dm = MNISTDataModule(seed=0)
    dm.setup()
    x1, y = dm.val_x[: args.num], dm.val_y[: args.num]
    rows = []
    for ckpt in args.ckpt.split(","):
        module = load_module(ckpt, device="cpu")
        for r in probe(module, x1, y, [float(v) for v in args.times.split(",")]):
            rows.append({"checkpoint": ckpt, **r})
    write_table(rows, args.out)
    print(format_table(rows))
    return rows


if __name__ == "__main__":
    main()
