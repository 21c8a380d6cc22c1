"""Learning curves from a ``gf evaluate --task image`` table over checkpoints of several training steps.

Reads ``{rows}.json``, takes each row's training step from its ``step`` (the checkpoint's ``global_step``, which
``gf evaluate`` records) or else from a checkpoint name such as ``.../epoch=7-step=500.ckpt``, and plots ``metric``
vs step, one line per series (:func:`gf.evaluation.table.series_key`: method, solver and every option it reads,
precision, noise std) x NFE x guidance. Writes the PNG and prints the table it plotted (series, NFE, w, step,
metric).

    python tools/plot_curves.py --rows results/image/mnist_curves.json --metric fd --out results/image/mnist_curves.png
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gf.evaluation.table import series_key, series_label  # noqa: E402  (torch-free)

#: what a line of a learning curve is not told apart by: the step is its x axis; NFE and w are named on their own
_NOT_SERIES = ("step", "steps", "seed", "guidance")


def step_of(row: dict) -> int:
    if row.get("step") is not None:
        return int(row["step"])
    checkpoint = str(row.get("checkpoint"))
    m = re.search(r"step=(\d+)", Path(checkpoint).name)
    if m is None:
        raise ValueError(f"cannot read the training step of checkpoint {checkpoint!r}: the row has no 'step' and "
                         "the name has no 'step=N'")
    return int(m.group(1))


def curves(rows: list[dict], metric: str) -> dict[tuple, list[tuple[int, float]]]:
    """``{(series, nfe, guidance): [(step, value), ...]}``, each line sorted by step; a series is
    :func:`gf.evaluation.table.series_key` without the step (every option the solver reads: a DDIM row's
    convention, a clipping, a time grid each make a line of its own)."""
    out: dict[tuple, list[tuple[int, float]]] = {}
    for r in rows:
        if metric not in r:
            raise KeyError(f"row for {r.get('checkpoint')} has no {metric!r}; columns: {sorted(r)}")
        key = (series_key(r, exclude=_NOT_SERIES), r["nfe"], r["guidance"])
        out.setdefault(key, []).append((step_of(r), float(r[metric])))
    return {k: sorted(v) for k, v in sorted(out.items(), key=lambda kv: str(kv[0]))}


def line_label(key: tuple, among=None) -> str:
    """``FM-OT (midpoint) NFE 20 w=1.0``: a :func:`curves` key (``among``: the keys plotted together, whose
    differing fields the series' label names)."""
    series, nfe, w = key
    return f"{series_label(series, [k[0] for k in among or ()])} NFE {nfe:g} w={w}"


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rows", required=True, help="the JSON table written by gf evaluate --task image")
    p.add_argument("--metric", nargs="+", default=["fd", "agreement"])
    p.add_argument("--out", required=True, help="PNG path")
    p.add_argument("--log", action="store_true", help="log scale for the first metric")
    args = p.parse_args(argv)
    path = Path(args.rows)
    if not path.is_file():
        sys.exit(f"plot_curves: {path} not found (run gf evaluate --task image ... --out {path.with_suffix('')})")
    rows = json.loads(path.read_text())
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.metric), figsize=(4.6 * len(args.metric), 3.6), squeeze=False)
    for j, metric in enumerate(args.metric):
        ax = axes[0][j]
        lines = curves(rows, metric)
        for key, pts in lines.items():
            series, nfe, w = key
            ax.plot(*zip(*pts), marker="o", label=line_label(key, lines),
                    linestyle="-" if str(w) in ("1", "1.0") else "--")
            for step, value in pts:
                print(f"{metric}\t{series_label(series, [k[0] for k in lines])}\tnfe={nfe:g}\tw={w}\tstep={step}"
                      f"\t{value:.4g}")
        ax.set_xlabel("training step")
        ax.set_ylabel({"fd": "domain FD (lower is better)", "fid": "FID", "agreement": "class agreement"}.get(metric, metric))
        if j == 0 and args.log:
            ax.set_yscale("log")
        ax.legend(fontsize=6)
        ax.grid(alpha=0.3)
    n = {r["num_samples"] for r in rows}
    fig.suptitle(f"{path.name}: {', '.join(map(str, sorted(n)))} samples per point, reference {rows[0]['reference']}",
                 fontsize=8)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
