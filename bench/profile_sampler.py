"""torch.profiler evidence for the sampler-overhead table: where ``module.sample``'s time goes beyond the net.

    python bench/profile_sampler.py [--net mnist] [--batch 1] [--nfe 20] [--threads 1]

Profiles (CPU activities) ``module.sample`` as shipped (``@torch.no_grad``) and inside ``torch.inference_mode``,
plus NFE bare forwards under each mode, and prints the total self-CPU time of each and the top operators of
the shipped call. Writes ``bench/results/profile_sampler_{net}_b{batch}.txt``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import RESULTS, build_module, example, machine, set_threads, stacked_inputs  # noqa: E402

from gf.guidance import guidance_batching  # noqa: E402


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--net", default="mnist")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--nfe", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    set_threads(a.threads)
    m = build_module(a.net).eval()
    kw = example(a.net, m, a.batch)
    t2, x2, c2, null = stacked_inputs(m, kw, "cpu")
    w = 1.5 if a.net.startswith("rl") else 2.0

    def fwd_loop(mode):
        with mode():
            for _ in range(a.nfe):
                m.net(t2, x2, c2, null_mask=null)

    def smp(mode):
        with mode():
            m.sample(guidance=w, steps=a.nfe, solver="euler", **kw)

    variants = {"forwards, inference_mode": lambda: fwd_loop(torch.inference_mode),
                "forwards, no_grad": lambda: fwd_loop(torch.no_grad),
                "sample as shipped (no_grad)": lambda: smp(torch.no_grad),
                "sample in inference_mode": lambda: smp(torch.inference_mode)}
    out, tables = [], {}
    with guidance_batching(True):
        for fn in variants.values():
            fn()  # warm
        for rnd in range(3):  # three rounds, interleaved; the table reports each
            for name, fn in variants.items():
                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    fn()
                ka = prof.key_averages()
                total = sum(e.self_cpu_time_total for e in ka)
                calls = sum(e.count for e in ka if e.key.startswith("aten::"))
                out.append(f"round {rnd}  {name:32s} self CPU {total / 1e3:9.2f} ms   aten calls {calls}")
                tables[name] = ka
    text = [f"{a.net} B={a.batch} NFE={a.nfe} euler, w={w}; {machine(a.threads)}", *out, "",
            "top operators, sample as shipped (last round):",
            tables["sample as shipped (no_grad)"].table(sort_by="self_cpu_time_total", row_limit=15)]
    res = "\n".join(text)
    print(res)
    path = RESULTS / f"profile_sampler_{a.net}_b{a.batch}.txt"
    path.write_text(res + "\n")
    return res


if __name__ == "__main__":
    main()
