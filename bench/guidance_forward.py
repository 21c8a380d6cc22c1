"""Batched 2B guided forward vs two separate passes, measured side by side in one run.

    python bench/guidance_forward.py [--batch 256] [--repeats 30] [--threads 2]

Prints a table and writes bench/results/guidance_forward.{csv,json}. The ratio column is
two-pass time / batched time (>1: batching is faster).
"""

from __future__ import annotations

import argparse

import torch

from gf.guidance import guided_velocity
from gf.nets import MLPVelocityNet
from gf.results import format_table, write_table
from timing import median_time  # bench/timing.py (the script's directory is on sys.path)


def two_pass(net, t, x, y, w):
    return (1 - w) * net(t, x, None) + w * net(t, x, y)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--batch", type=int, nargs="+", default=[16, 256, 4096])
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="bench/results/guidance_forward")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = MLPVelocityNet(dim=2, num_classes=10, width=a.width, depth=4).eval()
    rows = []
    with torch.no_grad():
        for b in a.batch:
            x, t, y = torch.randn(b, 2), torch.rand(b), torch.randint(0, 10, (b,))
            assert torch.allclose(guided_velocity(net, t, x, y, 2.0), two_pass(net, t, x, y, 2.0), atol=1e-5)
            # interleave the two variants so both see the same machine load
            tb, tt = [], []
            for _ in range(3):
                tb.append(median_time(lambda: guided_velocity(net, t, x, y, 2.0), a.repeats))
                tt.append(median_time(lambda: two_pass(net, t, x, y, 2.0), a.repeats))
            batched, twop = min(tb), min(tt)
            rows.append({"batch": b, "width": a.width, "threads": a.threads, "batched_ms": batched * 1e3,
                         "two_pass_ms": twop * 1e3, "ratio": twop / batched})
    print(format_table(rows, ["batch", "batched_ms", "two_pass_ms", "ratio"], floatfmt=".3f"))
    write_table(rows, a.out)


if __name__ == "__main__":
    main()
