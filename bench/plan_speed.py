"""Time per plan vs sampling steps K: guided flow (Euler, midpoint) vs the Decision Diffuser baseline (DDPM, DDIM).

    python bench/plan_speed.py [--batch 20] [--steps 1,2,5,10,20,50,100,200] [--repeats 5] [--threads 2]
                               [--returns results/rl/hopper_medium_steps_flow.json results/rl/hopper_medium_steps_diffusion.json]

The setting of ``fig:locomotion_time_comparison``: a batch of 20 plans of H = 64 states of dimension 11, guided
(w != 1, one batched 2B forward per NFE), the current state held fixed, under ``torch.inference_mode``. Nets:
the CPU configs' temporal U-Net (dim 32, mults 1,2,4) and Decision Diffuser's (dim 128, mults 1,4,8; only up to
``--dd-max-steps`` steps, it costs ~0.2-0.4 s per step here). Every time is the median of ``--repeats`` after a
warm-up, all methods measured side by side in one run. Untrained weights: the cost does not depend on them.

With ``--returns`` (the JSON files of ``gf evaluate --task rl`` over the same K for each method) it also reports the
speedup at equal return: the level is DDPM's return at its largest K minus one standard error; for each method
the smallest K whose mean return reaches it; speedup = DDPM's ms per plan at its K / the method's at its K.

Writes ``bench/results/plan_speed.{csv,json}`` and ``plan_speed.png``.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import torch

from gf.nets import TemporalUNet
from gf.parsing import int_list
from gf.paths import CosineDiffusionScheduler
from gf.plotting import _mpl
from gf.evaluation.table import ddim_convention, format_table, write_table
from tasks.rl.module import DiffusionPlanner, FlowPlanner, first_state_known
from timing import median_time  # bench/timing.py (the script's directory is on sys.path)

METHODS = (("flow", "euler"), ("flow", "midpoint"), ("diffusion", "ddpm"), ("diffusion", "ddim"))


def build(kind: str, dim: int, mults, horizon: int, d: int):
    torch.manual_seed(0)
    net = TemporalUNet(d, horizon, dim, mults)
    if kind == "flow":
        return FlowPlanner(net, d, 3).eval()
    return DiffusionPlanner(net, d, 3, scheduler=CosineDiffusionScheduler(200), sampling={"temperature": 0.5}).eval()


def speedups(returns_paths: list[str], ms: dict) -> list[dict]:
    rows = [r for path in returns_paths for r in json.loads(Path(path).read_text())]
    by = {}  # (kind, solver, DDIM convention): the two conventions reach a level at different K
    for r in rows:
        kind = "diffusion" if r["method"] == "diffusion" else "flow"
        by.setdefault((kind, r["solver"], ddim_convention(r)), []).append(r)
    ddpm = sorted(by.get(("diffusion", "ddpm", None), []), key=lambda r: r["steps"])
    if not ddpm:
        return []
    level = ddpm[-1]["normalized_return_mean"] - ddpm[-1]["normalized_return_se"]
    out = []
    k_ref = next((r["steps"] for r in ddpm if r["normalized_return_mean"] >= level), None)
    for (kind, solver, eps), rs in by.items():
        rs = sorted(rs, key=lambda r: r["steps"])
        k = next((r["steps"] for r in rs if r["normalized_return_mean"] >= level), None)
        t, t_ref = ms.get(((kind, solver), k)), ms.get((("diffusion", "ddpm"), k_ref))  # a plan's time: by solver
        out.append({"method": kind, "solver": solver, "ddim_eps": eps, "level": level, "steps_to_level": k,
                    "ms_per_plan": t, "ddpm_steps_to_level": k_ref, "ddpm_ms_per_plan": t_ref,
                    "speedup_vs_ddpm": (t_ref / t) if (t and t_ref) else None})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=20)
    p.add_argument("--horizon", type=int, default=64)
    p.add_argument("--state-dim", type=int, default=11)
    p.add_argument("--steps", type=int_list, default=[1, 2, 5, 10, 20, 50, 100, 200])
    p.add_argument("--dd-max-steps", type=int, default=10, help="largest K timed with Decision Diffuser's net")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--returns", nargs="+", default=None,
                   help="gf evaluate --task rl JSON files over K (flow and diffusion), for the speedup at equal return")
    p.add_argument("--out", default="bench/results/plan_speed")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    b, h, d = args.batch, args.horizon, args.state_dim
    g = torch.Generator().manual_seed(0)
    start = torch.randn(b, 1, d, generator=g).expand(b, h, d).contiguous()
    known = first_state_known(start)
    cond = torch.full((b, 1), 0.8)
    rows, ms = [], {}
    for net_name, dim, mults, max_k in (("cpu (dim 32, 1,2,4)", 32, (1, 2, 4), max(args.steps)),
                                        ("decision diffuser (dim 128, 1,4,8)", 128, (1, 4, 8), args.dd_max_steps)):
        modules = {kind: build(kind, dim, mults, h, d) for kind in ("flow", "diffusion")}
        for k in args.steps:
            if k > max_k:
                continue
            for kind, solver in METHODS:
                m = modules[kind]
                x0 = torch.randn(start.shape, generator=g)

                def plan():
                    with torch.inference_mode():
                        m.sample(cond=cond, guidance=2.0, steps=k, solver=solver, known=known, x0=x0,
                                 generator=torch.Generator().manual_seed(1))

                t = median_time(plan, args.repeats if k <= 50 else max(2, args.repeats // 2))
                row = {"net": net_name, "method": kind, "solver": solver, "steps": k, "nfe": m.last_nfe,
                       "batch": b, "horizon": h, "state_dim": d, "ms_per_plan": 1000 * t,
                       "ms_per_nfe": 1000 * t / m.last_nfe, "threads": args.threads,
                       "machine": f"{platform.machine()} {platform.processor() or ''}".strip()}
                rows.append(row)
                if net_name.startswith("cpu"):
                    ms[((kind, solver), k)] = 1000 * t
                print(format_table([row], ["net", "method", "solver", "steps", "nfe", "ms_per_plan", "ms_per_nfe"]),
                      flush=True)
    write_table(rows, args.out)
    print(format_table(rows, ["net", "method", "solver", "steps", "nfe", "ms_per_plan", "ms_per_nfe"]))
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(6, 4))
    for kind, solver in METHODS:
        pts = [(r["steps"], r["ms_per_plan"]) for r in rows if r["net"].startswith("cpu") and r["solver"] == solver]
        ax.plot(*zip(*pts), marker="o", label=f"{kind} {solver}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("sampling steps K")
    ax.set_ylabel(f"ms per plan (batch {b}, {args.threads} threads)")
    ax.set_title(f"CPU time per plan, H={h}, state dim {d}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(Path(args.out).with_suffix(".png"), dpi=120)
    if args.returns:
        sp = speedups(args.returns, ms)
        if sp:
            write_table(sp, args.out + "_speedup")
            print(format_table(sp, ["method", "solver", "level", "steps_to_level", "ms_per_plan",
                                    "ddpm_steps_to_level", "ddpm_ms_per_plan", "speedup_vs_ddpm"]))


if __name__ == "__main__":
    main()
