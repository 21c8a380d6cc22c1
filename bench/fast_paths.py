"""Fast paths: bf16 autocast and ``torch.compile``, for a training step and for guided sampling, vs fp32 eager.

    python bench/fast_paths.py [--nets mnist,rl_cpu] [--threads 2] [--repeats 5] [--nfe 10] [--compile]
                               [--compile-mode reduce-overhead] [--ckpt mnist=runs/mnist_fmot/checkpoints/last.ckpt]

For each shipped net (untrained weights, unless ``--ckpt NAME=PATH`` gives trained ones) the variants run
interleaved after warm-up (``bench/timing.py``), on the wall clock (``--clock``; process CPU time for one thread on a
CPU, where it is steadier under other processes' load):

* ``train``: one step of the module's flow loss (CFM / eps, per-sample dropout; the RL inverse-dynamics loss is
  left out), backward and Adam at the config's learning rate, at the config's batch size: ``fp32`` eager; ``bf16`` under ``torch.autocast(bfloat16)``, which is
  what Lightning's ``trainer.precision: bf16-mixed`` runs; with ``--compile`` also ``compile`` and
  ``compile_bf16`` (``GuidedFlowModule(compile=True)``, i.e. ``nn.Module.compile``; ``--compile-mode
  reduce-overhead`` is ``compile: {mode: reduce-overhead}``, which captures CUDA graphs on a GPU);
* ``sample``: ``module.sample`` (guided, w = 2, Euler, ``--nfe`` evaluations) at the task batch, ``fp32`` vs
  ``precision="bf16"`` (a module's ``sampling: {precision: bf16}``; compiled too with ``--compile``).

``speedup`` is fp32 eager / variant. ``compile_s`` is the wall time of the first (compiling) call, reported
apart. For sampling, ``rel_err`` is ``||x_variant - x_fp32|| / ||x_fp32||`` of the samples from the same noise
(with trained weights this is the number that matters; the metric it reaches is measured with
``gf evaluate --precision bf16``, README). Writes ``bench/results/fast_paths.{csv,json}``.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import RESULTS, build_module, example, machine, resolved_config, set_threads, sync, write_results  # noqa: E402
from timing import interleaved  # noqa: E402

from gf.evaluation.table import write_table  # noqa: E402

TRAIN_BATCH = {"mnist": 64, "rl_cpu": 64, "tts": 16}
SAMPLE_BATCH = {"mnist": 64, "rl_cpu": 20, "tts": 8}


def _module(name: str, device, ckpt: str | None, compile_: bool, mode: str | None = None):
    if ckpt:
        from gf.evaluation.sweep import load_module

        module = load_module(ckpt, device=device)
    else:
        module = build_module(name, device)
    module = copy.deepcopy(module)
    if compile_:
        module.net.compile(**({"mode": mode} if mode else {}))
    return module


def _train_step(name: str, module, device, bf16: bool):
    """A closure running one training step of ``module`` on a fixed batch (the config's optimizer)."""
    cfg = resolved_config(name)
    opt_spec = cfg["model"]["init_args"].get("optimizer")
    lr = (opt_spec or {}).get("init_args", {}).get("lr", 1e-4)
    optimizer = torch.optim.Adam(module.parameters(), lr=lr)
    kw = example(name, module, TRAIN_BATCH[name], device)
    g = torch.Generator(device="cpu").manual_seed(0)
    x1 = torch.randn((TRAIN_BATCH[name], *kw["shape"]), generator=g).to(device)
    cond = kw["cond"]
    known = kw.get("known")
    module.train()

    def step():
        with torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
            loss = module.loss(x1, cond, **({"known": known} if known is not None else {}))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        sync(device)

    return step


def _sampler(name: str, module, device, nfe: int, precision: str):
    kw = example(name, module, SAMPLE_BATCH[name], device)
    module.eval()
    out = {}

    def run():
        g = torch.Generator(device=device).manual_seed(0)
        out["x"] = module.sample(guidance=2.0, steps=nfe, solver="euler", generator=g, precision=precision, **kw)
        sync(device)

    return run, out


def _first_call(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--nets", default="mnist,rl_cpu")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--nfe", type=int, default=10)
    p.add_argument("--compile", action="store_true", help="also torch.compile variants (minutes of compiling on a CPU)")
    p.add_argument("--compile-mode", default=None,
                   help="torch.compile mode, e.g. reduce-overhead (CUDA graphs on a GPU) or max-autotune")
    p.add_argument("--ckpt", action="append", default=[], help="NAME=PATH: trained weights for net NAME")
    p.add_argument("--clock", choices=("wall", "cpu"), default=None,
                   help="wall clock or process CPU time (default: CPU time for one thread on a CPU, else the wall "
                        "clock; with several threads, CPU time also counts threads spinning at barriers)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(RESULTS / "fast_paths"))
    args = p.parse_args(argv)
    set_threads(args.threads)
    clock = args.clock or ("cpu" if args.device == "cpu" and args.threads == 1 else "wall")
    ckpts = dict(c.split("=", 1) for c in args.ckpt)
    rows = []
    for name in [n.strip() for n in args.nets.split(",") if n.strip()]:
        variants = [("fp32", False, False), ("bf16", True, False)]
        if args.compile:
            variants += [("compile", False, True), ("compile_bf16", True, True)]
        mods = {v: _module(name, args.device, ckpts.get(name), c, args.compile_mode) for v, _, c in variants}
        # training
        steps = {v: _train_step(name, mods[v], args.device, bf16) for v, bf16, _ in variants}
        first = {v: _first_call(fn) for v, fn in steps.items()}
        t = interleaved(steps, args.repeats, warmup=1, clock=clock)
        for v, _, c in variants:
            rows.append({"net": name, "phase": "train", "batch": TRAIN_BATCH[name], "variant": v,
                         "ms": 1e3 * t[v], "speedup": t["fp32"] / t[v],
                         "compile_s": first[v] if c else None, "rel_err": None})
        # sampling (the trained or initial weights: training above changed each copy differently, so reload)
        mods = {v: _module(name, args.device, ckpts.get(name), c, args.compile_mode) for v, _, c in variants}
        samplers = {v: _sampler(name, mods[v], args.device, args.nfe, "bf16" if bf16 else "32")
                    for v, bf16, _ in variants}
        fns = {v: s[0] for v, s in samplers.items()}
        first = {v: _first_call(fn) for v, fn in fns.items()}
        t = interleaved(fns, args.repeats, warmup=1, clock=clock)
        ref = samplers["fp32"][1]["x"]
        for v, _, c in variants:
            x = samplers[v][1]["x"]
            rows.append({"net": name, "phase": f"sample nfe {args.nfe}", "batch": SAMPLE_BATCH[name], "variant": v,
                         "ms": 1e3 * t[v], "speedup": t["fp32"] / t[v], "compile_s": first[v] if c else None,
                         "rel_err": float((x - ref).norm() / ref.norm()),
                         "weights": "trained" if ckpts.get(name) else "untrained"})
        write_table(rows, args.out)  # partial results survive a time limit
    meta = machine(args.threads, args.device)
    meta["clock"] = {"cpu": "process CPU time", "wall": "wall clock"}[clock]
    write_results(rows, args.out, meta, columns=["net", "phase", "batch", "variant", "ms", "speedup", "compile_s",
                                                 "rel_err"])
    return rows


if __name__ == "__main__":
    main()
