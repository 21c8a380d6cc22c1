"""Batched guidance: one 2B forward vs two B forwards per guided evaluation, on the shipped nets, side by side.

    python bench/guidance_forward.py [--nets mlp,mnist,rl_cpu,tts] [--threads 1] [--device cpu] [--seconds 3]

For each net and batch size B it times, interleaved (A, B, C, A, B, C, ... after warm-up; medians),
``gf.guidance.guided_velocity(net, t, x, cond, w)`` with

* ``batched=True``: one forward of the 2B stacked batch (conditional + null);
* ``batched=False``: two forwards of B (conditional, then null with an all-true ``null_mask``);
* ``batched="auto"``: the default, :func:`gf.guidance.choose_batched` (always batched on an accelerator; on a CPU
  batched while one B forward costs at most ``gf.guidance.CPU_BATCHED_MAX_FLOPS``).

Columns: ``gflop_b`` = FLOPs of one B forward (matmuls, convolutions, attention; what the rule reads),
``speedup_batched`` = two-pass time / batched time (> 1: batching is faster), ``auto`` = the rule's pick,
``auto_vs_best`` = auto's time / the faster variant's (1.0 when it picked right), ``max_abs_diff`` between the two
paths (they compute the same field). Nets: ``mlp`` (the 2-D toy MLP, width 256, depth 4, as before), ``mnist``,
``rl_cpu``, ``rl_dd``, ``tts``, ``imagenet64`` (bench/common.py). Repeats per cell: as many as fit ``--seconds``
per variant (at least ``--min-repeats``). The clock is process CPU time on a CPU (steady under the load of other
processes), the wall clock (synchronised) on CUDA.

Writes ``bench/results/guidance_forward[...].{csv,json}`` and ``..._machine.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import RESULTS, build_module, parse_batches, example, machine, set_threads, sync, write_results  # noqa: E402
from timing import interleaved  # noqa: E402

from gf.guidance import CPU_BATCHED_MAX_FLOPS, _counted_call, choose_batched, guided_velocity  # noqa: E402
from gf.nets import MLPVelocityNet  # noqa: E402
from gf.evaluation.table import write_table  # noqa: E402

BATCHES = {"mlp": [16, 256, 1024, 4096], "mnist": [1, 4, 16, 32, 64], "rl_cpu": [1, 20, 64, 128, 256], "rl_dd": [1, 20],
           "tts": [1, 4, 8, 16], "imagenet64": [1, 4, 16, 64]}


def inputs(name, b, device):
    """``(net, x, cond)`` for a batch of ``b``."""
    if name == "mlp":
        torch.manual_seed(0)
        net = MLPVelocityNet(dim=2, num_classes=10, width=256, depth=4).to(device).eval()
        return net, torch.randn(b, 2, device=device), torch.randint(0, 10, (b,), device=device)
    module = build_module(name, device).eval()
    kw = example(name, module, b, device)
    return module.net, torch.randn((b, *kw["shape"]), device=device), kw["cond"]


def flops_per_sample(net, x, cond) -> float:
    with torch.inference_mode():
        _, flops = _counted_call(lambda: net(torch.tensor(0.5, device=x.device), x[:1],
                                             cond[:1] if isinstance(cond, torch.Tensor) else {k: v[:1] for k, v in cond.items()}))
    return float(flops or 0.0)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--nets", default="mlp,mnist,rl_cpu,tts")
    p.add_argument("--batches", default=None, help="e.g. 'mnist:1,4;tts:1' (default: BATCHES)")
    p.add_argument("--guidance", type=float, default=2.0)
    p.add_argument("--seconds", type=float, default=2.0, help="time per variant and cell (sets the repeats)")
    p.add_argument("--min-repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(RESULTS / "guidance_forward"))
    a = p.parse_args(argv)
    set_threads(a.threads)
    batches = parse_batches(a.batches, BATCHES)
    dev = torch.device(a.device)
    clock = "wall" if dev.type == "cuda" else "cpu"
    sy = lambda: sync(dev)  # noqa: E731
    rows = []
    for name in a.nets.split(","):
        for b in batches[name]:
            net, x, cond = inputs(name, b, dev)
            t, w = torch.tensor(0.5, device=dev), a.guidance
            fps = flops_per_sample(net, x, cond)
            with torch.inference_mode():
                yb = guided_velocity(net, t, x, cond, w, batched=True)
                yt = guided_velocity(net, t, x, cond, w, batched=False)
                fns = {v: (lambda v=v: guided_velocity(net, t, x, cond, w, batched=v)) for v in (True, False, "auto")}
                one = interleaved({"b": fns[True]}, 2, sync=sy, clock=clock)["b"]
                reps = max(a.min_repeats, int(a.seconds / max(one, 1e-6)))
                r = interleaved(fns, reps, warmup=1, sync=sy, clock=clock)
            pick = choose_batched(dev.type, b, fps)
            row = {"net": name, "batch": b, "gflop_b": b * fps / 1e9, "batched_ms": r[True] * 1e3,
                   "two_pass_ms": r[False] * 1e3, "auto_ms": r["auto"] * 1e3,
                   "speedup_batched": r[False] / r[True], "auto": "batched" if pick else "two_pass",
                   "auto_vs_best": r["auto"] / min(r[True], r[False]), "repeats": reps,
                   "max_abs_diff": float((yb - yt).abs().max()), "threads": a.threads, "clock": clock}
            rows.append(row)
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
            write_table(rows, a.out)  # partial results survive a time limit
    meta = {**machine(a.threads, dev), "cpu_batched_max_flops": CPU_BATCHED_MAX_FLOPS, "guidance": a.guidance}
    write_results(rows, a.out, meta, ["net", "batch", "gflop_b", "batched_ms", "two_pass_ms", "speedup_batched", "auto",
                                      "auto_vs_best", "repeats", "max_abs_diff"])
    return rows


if __name__ == "__main__":
    main()
