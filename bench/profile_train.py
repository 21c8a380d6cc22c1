"""torch.profiler view of one training step of a shipped config's net: where the main job's time goes.

    python bench/profile_train.py [--net mnist] [--steps 5] [--threads 2] [--precision bf16|32]

Runs ``--steps`` steps of the module's own loss, backward and Adam at the config's batch size (after 3 warm-up
steps), under ``torch.autocast(bfloat16)`` for ``--precision bf16`` (what ``trainer.precision: bf16-mixed``
runs), and writes the top operators by self CPU time with the counted GFLOP per step
(``torch.utils.flop_counter``) to ``bench/results/profile_train_{net}_{precision}.txt``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import RESULTS, build_module, machine, set_threads  # noqa: E402
from fast_paths import TRAIN_BATCH, _train_step  # noqa: E402


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--net", default="mnist")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--precision", choices=("bf16", "32"), default="bf16")
    a = p.parse_args(argv)
    set_threads(a.threads)
    module = build_module(a.net)
    step = _train_step(a.net, module, "cpu", bf16=a.precision == "bf16")
    for _ in range(3):
        step()
    with FlopCounterMode(display=False) as flops:
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(a.steps):
            step()
    events = prof.key_averages()
    total_ms = sum(e.self_cpu_time_total for e in events) / 1e3 / a.steps
    gflop = flops.get_total_flops() / 1e9
    head = (f"{a.net}, batch {TRAIN_BATCH[a.net]}, precision {a.precision}, {a.threads} thread(s): "
            f"{gflop:.1f} GFLOP per step (forward + backward), {total_ms:.0f} ms self CPU per step under the "
            f"profiler; {machine(a.threads)}")
    text = head + "\n" + events.table(sort_by="self_cpu_time_total", row_limit=20)
    print(text)
    out = RESULTS / f"profile_train_{a.net}_{a.precision}.txt"
    out.write_text(text)
    return text


if __name__ == "__main__":
    main()
