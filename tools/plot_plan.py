#!/usr/bin/env python
"""The plan figure (``fig:hopper_traj``): a dataset window's true states vs the plan generated from its first state.

    python tools/plot_plan.py --ckpt runs/d4rl/hopper_medium_flow_cpu --data data/d4rl/hopper-medium-s0.hdf5 \
        --rtg 0.8 --guidance 3.0 --out results/rl/hopper_plan.png

A window of ``H`` states is drawn (``--seed``) from the validation episodes that last the whole window; the planner
samples ``s_0..s_{H-1}`` given its first state (held fixed, ``algo:sampling_rl``) and the target return. Top panel:
the true states; bottom: the plan (both unnormalized, one line per state dimension). The normalized-unit RMSE
between them is printed and written to ``{out}.json`` with the settings.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from datamodules.d4rl import D4RLDataModule  # noqa: E402
from gf.parsing import guidance_list  # noqa: E402
from gf.plotting import _mpl  # noqa: E402
from gf.evaluation.sweep import load_module, resolve_checkpoint  # noqa: E402
from tasks.rl.module import first_state_known  # noqa: E402


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data", required=True, help="the D4RL file the window is drawn from")
    p.add_argument("--rtg", type=float, default=0.8)
    p.add_argument("--guidance", type=guidance_list, default=[3.0])
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--solver", default=None)
    p.add_argument("--noise-std", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/rl/hopper_plan.png")
    args = p.parse_args(argv)

    ckpt = resolve_checkpoint(args.ckpt)
    module = load_module(ckpt, device="cpu")
    meta = module.rl_meta
    horizon = int(meta["horizon"])
    dm = D4RLDataModule(args.data, horizon=horizon, env_id=meta.get("env_id"), batch_size=1,
                        val_fraction=float(meta.get("val_fraction", 0.1)), seed=int(meta.get("split_seed", 0)))
    dm.setup("fit")
    ds = dm.val_set if len(dm.val_set) else dm.train_set
    full = [i for i in range(len(ds)) if bool(ds[i]["mask"].all())]
    if not full:
        sys.exit(f"plot_plan: no window of {horizon} valid steps in {args.data}")
    rng = np.random.default_rng(args.seed)
    item = ds[full[int(rng.integers(len(full)))]]
    mean = torch.as_tensor(meta["state_mean"], dtype=torch.float32)
    std = torch.as_tensor(meta["state_std"], dtype=torch.float32)
    true = (item["x"] * dm.state_std + dm.state_mean)  # the data's own normalization -> raw states
    start = ((true[0] - mean) / std)[None, None].expand(1, horizon, -1).contiguous()
    g = torch.Generator().manual_seed(args.seed)
    x0 = args.noise_std * torch.randn(start.shape, generator=g)
    plan = module.sample(cond=torch.tensor([[args.rtg]]), guidance=args.guidance[0], steps=args.steps,
                         solver=args.solver, known=first_state_known(start), x0=x0, generator=g)[0]
    plan_raw = plan * std + mean
    rmse = float(torch.sqrt(torch.mean(((plan_raw - true) / std) ** 2)))

    plt = _mpl()
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True, sharey=True)
    for ax, seq, title in ((axes[0], true, "dataset window (true states)"),
                           (axes[1], plan_raw, f"plan from its first state: rtg {args.rtg}, w {args.guidance[0]}, "
                                               f"{module.last_nfe} NFE")):
        ax.plot(seq.numpy())
        ax.set_title(title, fontsize=10)
        ax.set_ylabel("state value")
    axes[1].set_xlabel("plan step")
    fig.suptitle(f"{meta.get('env_id')} {Path(args.data).name}: RMSE {rmse:.3f} (normalized units)", fontsize=10)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    summary = {"png": str(out), "checkpoint": str(ckpt), "data": args.data, "rtg": args.rtg,
               "guidance": args.guidance[0] if isinstance(args.guidance[0], float) else str(args.guidance[0]),
               "nfe": module.last_nfe, "rmse_normalized": rmse, "seed": args.seed, "noise_std": args.noise_std}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
