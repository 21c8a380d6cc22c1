"""The main job's cost per U-Net variant: FLOPs of a training step and its time, side by side.

    python bench/main_job.py --threads 2                 # every variant, interleaved; writes bench/results/main_job.*

The main job is ``gf fit -c configs/mnist_fmot.yaml`` (2,000 steps of batch 64 on MNIST-5k, 32x32). A variant sets
the ADM U-Net's width, depth (res blocks per level), attention resolutions or dropout; the rest (data, optimizer,
EMA, the flow) is the shipped config. For each variant: parameters, forward FLOPs of a batch (linear and
convolution layers, counted by hooks; a training step is about 3x that), and the median wall and process-CPU time of
a training step (forward, backward, Adam) under the precision ``auto`` picks on this machine, measured interleaved
after warm-up. The quality of a variant is measured by training it (``gf fit`` with the same overrides) and scoring
it (``VARIANT=name tools/mnist_results.sh mainjob``); this script only prices it.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, build_module, machine, set_threads, write_results  # noqa: E402
from bench.timing import interleaved_clocks  # noqa: E402

#: name -> the ADM U-Net's init args that differ between variants (the rest is configs/mnist_fmot.yaml's net: 16
#: channels, multipliers 1,2,4, attention at 8x8). ``res1_nodrop`` is the shipped net (1 res block per level, no
#: dropout); ``res2_drop`` is the net the MNIST results tables were made with (2 res blocks, dropout 0.1).
VARIANTS = {
    "res2_drop": {"num_res_blocks": 2, "dropout": 0.1},
    "res1_nodrop": {"num_res_blocks": 1, "dropout": 0.0},
    "res1_drop": {"num_res_blocks": 1, "dropout": 0.1},
    "res2_nodrop": {"num_res_blocks": 2, "dropout": 0.0},
    "res1_noattn": {"num_res_blocks": 1, "dropout": 0.0, "attention_resolutions": []},
    "ch12_res1": {"model_channels": 12, "num_res_blocks": 1, "dropout": 0.0, "num_head_channels": 24},
}


def variant_module(overrides: dict):
    from gf.nets import ADMUNet

    module = build_module("mnist")
    torch.manual_seed(0)
    module.net = ADMUNet(**{**module.net.init_args, **overrides})
    return module


def forward_flops(module, batch: int) -> float:
    from gf.guidance import _counted_call

    x = torch.randn(batch, 1, 32, 32)
    y = torch.randint(0, 10, (batch,))
    t = torch.rand(batch)
    with torch.no_grad():
        _, flops = _counted_call(lambda: module.net(t, x, y))
    return float(flops or 0.0)


def step_fn(module, batch: int, precision: str):
    opt = torch.optim.Adam(module.parameters(), lr=5e-4)
    x = torch.rand(batch, 1, 32, 32) * 2 - 1
    y = torch.randint(0, 10, (batch,))
    module.train()
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if precision == "bf16" else contextlib.nullcontext

    def step():
        opt.zero_grad(set_to_none=True)
        with ctx():
            loss = module.loss(x, y)
        loss.backward()
        opt.step()

    return step


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--repeats", type=int, default=8)
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated names of VARIANTS")
    p.add_argument("--out", default=str(RESULTS / "main_job"))
    args = p.parse_args(argv)
    set_threads(args.threads)
    from gf.precision import resolve_sample_precision

    precision = resolve_sample_precision("auto", "cpu")
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        sys.exit(f"main_job.py: unknown variant(s) {unknown}; choose from {', '.join(VARIANTS)}")
    modules = {n: variant_module(VARIANTS[n]) for n in names}
    clocks = interleaved_clocks({n: step_fn(m, args.batch, precision) for n, m in modules.items()}, args.repeats,
                                warmup=2)
    base = clocks[names[0]]
    rows = []
    for n in names:
        f = forward_flops(modules[n], args.batch)
        rows.append({"variant": n, "overrides": str(VARIANTS[n]) or "-",
                     "params_M": sum(q.numel() for q in modules[n].net.parameters()) / 1e6,
                     "fwd_GFLOP": f / 1e9, "step_GFLOP_approx": 3 * f / 1e9,
                     "step_s_wall": clocks[n]["wall"], "step_s_cpu": clocks[n]["cpu"],
                     "speedup_vs_first": base["wall"] / clocks[n]["wall"],
                     "minutes_2000_steps": 2000 * clocks[n]["wall"] / 60, "precision": precision,
                     "batch": args.batch, "threads": args.threads})
    write_results(rows, args.out, machine(args.threads), floatfmt=".3g")


if __name__ == "__main__":
    main()
