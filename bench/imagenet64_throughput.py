"""ImageNet-64 training throughput of ``configs/imagenet64_fmot.yaml`` on one device: img/s and peak memory.

    python bench/imagenet64_throughput.py [--batch 256] [--steps 30] [--warmup 10] [--device cuda]
                                          [--extra=--model.init_args.net.init_args.model_channels=32 ...]

The paper's net and optimizer (ADM U-Net, 196 channels, depth 3, attention at 32/16/8, Adam 1e-4, EMA 0.9999,
``bf16-mixed`` as the config ships) under ``gf``'s LightningCLI in-process, on one device (``devices=1``,
``strategy=auto``: the per-GPU part of the config's 8-GPU DDP run, batch 256 per GPU), fed by
``datamodules.images.RandomImageDataModule`` (random 64x64 images in memory; the loader is not what is measured
here -- ``bench/data_headroom.py`` measures the npz and shard loaders). Throughput = batch / the mean step time
after ``--warmup`` steps (interval between batch starts, synchronised), peak memory =
``torch.cuda.max_memory_allocated`` / ``max_memory_reserved`` over the run. On a CPU (a smoke run of the script)
give a small ``--batch`` and ``--extra`` overrides for a small net.

Writes ``bench/results/imagenet64_throughput.{csv,json}`` (``--out``) and ``..._machine.json``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import CONFIGS, RESULTS, machine, set_threads, write_results  # noqa: E402
from train_overhead import StepClock, make_cli  # noqa: E402


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--precision", default=None, help="override the config's precision (default: bf16-mixed)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--extra", action="append", default=[], help="one more CLI argument for the config (repeat), e.g. --extra=--trainer.max_time=00:00:05:00")
    p.add_argument("--out", default=str(RESULTS / "imagenet64_throughput"))
    a = p.parse_args(argv)
    set_threads(a.threads)
    dev = torch.device(a.device)
    from datamodules.images import RandomImageDataModule

    rows = []
    with tempfile.TemporaryDirectory(prefix="gf_bench_in64_") as tmp:
        args = ["--trainer.devices=1", "--trainer.strategy=auto", "--trainer.enable_progress_bar=false",
                f"--trainer.accelerator={'gpu' if dev.type == 'cuda' else 'cpu'}",
                f"--data.init_args.batch_size={a.batch}", "--data.init_args.root=/nonexistent"]
        if a.precision:
            args.append(f"--trainer.precision={a.precision}")
        cli = make_cli(CONFIGS["imagenet64"], Path(tmp), a.steps, args + list(a.extra))
        dm = RandomImageDataModule(image_size=64, channels=3, num_classes=1000, num_images=a.batch * 4 + 4,
                                   batch_size=a.batch)
        clock = StepClock(dev)
        cli.trainer.callbacks.insert(0, clock)
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        status = "ok"
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cli.trainer.fit(cli.model, datamodule=dm)
        except torch.cuda.OutOfMemoryError as e:  # report it rather than fail the whole GPU script
            status = f"OOM: {str(e).splitlines()[0][:120]}"
        st = clock.stamps[a.warmup:]
        n = len(st) - 1
        row = {"config": "configs/imagenet64_fmot.yaml", "batch_per_device": a.batch,
               "precision": str(cli.trainer.precision), "params_M": sum(p.numel() for p in cli.model.net.parameters()) / 1e6,
               "steps_timed": max(n, 0), "status": status}
        if n >= 1:
            step_s = (st[-1][0] - st[0][0]) / n
            row.update({"step_s": step_s, "img_s": a.batch / step_s})
        if dev.type == "cuda":
            row.update({"peak_alloc_GiB": torch.cuda.max_memory_allocated(dev) / 2**30,
                        "peak_reserved_GiB": torch.cuda.max_memory_reserved(dev) / 2**30})
        rows.append(row)
    meta = machine(a.threads, dev)
    write_results(rows, a.out, meta, floatfmt=".4g")
    return rows


if __name__ == "__main__":
    main()
