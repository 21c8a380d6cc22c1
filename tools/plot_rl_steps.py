#!/usr/bin/env python
"""``fig:locomotion_diffusion_step_comparison``: normalized return vs sampling steps K, one line per run and series
(:func:`gf.evaluation.table.series_key`: the solver and every option it reads, w, precision, noise std).

    python tools/plot_rl_steps.py results/rl/hopper_medium_steps_flow.json results/rl/hopper_medium_steps_diffusion.json \
        --out results/rl/hopper_medium_steps.png

Reads the JSON rows of ``gf evaluate --task rl``; error bars are one standard error over episodes; the dashed
line is the dataset's own average normalized return. Also prints the rows as a markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gf.plotting import _mpl  # noqa: E402
from gf.evaluation.table import series_key, series_label  # noqa: E402


def line_key(row: dict) -> tuple:
    """The line of a row: :func:`gf.evaluation.table.series_key` over everything but K (the x axis) and the episode
    seed, with the run (its directory name, else the row's method) as the method: a ``ddim`` row's ``ddim_eps``, an
    ancestral row's temperature, a time grid, a guidance weight each make a line of their own."""
    run = Path(row["checkpoint"]).parent.parent.name if "checkpoints" in row["checkpoint"] else row["method"]
    return series_key({**row, "method": run}, exclude=("steps", "seed"))


def line_name(row_or_key, among=None) -> str:
    """``"dd (ddim, raw)"``: a row's (or :func:`line_key`'s) line as text; ``among``: the lines plotted together,
    whose differing w, precision or noise std the name then says."""
    key = line_key(row_or_key) if isinstance(row_or_key, dict) else row_or_key
    return series_label(key, among)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rows", nargs="+")
    p.add_argument("--out", default="results/rl/hopper_medium_steps.png")
    args = p.parse_args(argv)
    rows = []
    for f in args.rows:
        if not Path(f).exists():
            print(f"plot_rl_steps: {f} does not exist (not computed yet); plotting the others")
            continue
        rows += json.loads(Path(f).read_text())
    if not rows:
        sys.exit("plot_rl_steps: none of the given result files exists")
    by_key: dict[tuple, list] = {}
    for r in rows:  # one line per run (its directory name) and series (the solver and its options, w, ...)
        by_key.setdefault(line_key(r), []).append(r)
    lines = {line_name(k, by_key): rs for k, rs in by_key.items()}
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, rs in lines.items():
        rs = sorted(rs, key=lambda r: r["steps"])
        ax.errorbar([r["steps"] for r in rs], [r["normalized_return_mean"] for r in rs],
                    yerr=[r["normalized_return_se"] for r in rs], marker="o", capsize=3, label=name)
    data = rows[0]["dataset_normalized_return"]
    ax.axhline(data, ls="--", color="gray", label=f"dataset ({data:.3f})")
    ax.set_xscale("log")
    ax.set_xlabel("sampling steps K")
    ax.set_ylabel("normalized return")
    r0 = rows[0]
    ax.set_title(f"{r0['env']}: rtg {r0['rtg']}, replan every {r0['replan_every']}, {r0['episodes']} episodes", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print("| method | K | NFE | normalized return | mean length | ms per plan |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, rs in lines.items():
        for r in sorted(rs, key=lambda r: r["steps"]):
            print(f"| {name} | {r['steps']} | {r['nfe_per_plan']:.0f} | {r['normalized_return_mean']:.3f} +- "
                  f"{r['normalized_return_se']:.3f} | {r['mean_length']:.0f} | {r['ms_per_plan']:.0f} |")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
