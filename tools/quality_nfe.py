"""Quality against NFE per method (issue 36's table and figure): each method's best guidance weight at each NFE.

A *method* is one checkpoint sampled one way: the rows' (checkpoint, solver, temperature, guide) -- classifier-free
guidance and autoguidance with each guide are separate methods. For each method and NFE the weight ``w`` is the one
with the best ``--metric`` among the rows of ``--val`` (the selection rows; default: ``--rows`` themselves, as for
the MNIST FID against the training digits), and the reported value is the ``--rows`` row of that setting (test
episodes or utterances when ``--val`` holds the validation ones). Writes ``{out}.csv`` / ``{out}.json`` (one row per
method and NFE), ``{out}.png`` (the metric against NFE, one line per method) and prints a Markdown table.

    python tools/quality_nfe.py --rows results/image/mnist_beyond.json --metric fid --minimize \\
        --name mnist_fmot/=FM-OT --name step=500=step-500 --name guide_small=small net --out results/image/mnist_beyond_best
    python tools/quality_nfe.py --val results/rl/planner/val/a.json --rows results/rl/planner/test/a.json \\
        --metric normalized_return_mean --maximize --out results/rl/beyond_best

``--name PATTERN=LABEL`` names a checkpoint or a guide whose path contains ``PATTERN`` (a guide by the rows'
``guide_checkpoint``, else its weights hash). NFE is the rows' ``nfe`` (``nfe_per_plan`` for planning rows).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gf.evaluation.table import write_table  # noqa: E402

__all__ = ["method_key", "nfe_of", "best_per_nfe", "main"]


def load(paths: list[str]) -> list[dict]:
    rows: list[dict] = []
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no result table")
        got = json.loads(path.read_text())
        if not isinstance(got, list):
            raise ValueError(f"{path}: expected a JSON list of rows, got {type(got).__name__}")
        rows += got
    if not rows:
        raise ValueError(f"{', '.join(paths)}: no rows")
    return rows


def nfe_of(row: dict) -> float:
    for key in ("nfe", "nfe_per_plan"):
        if row.get(key) is not None:
            return float(row[key])
    raise ValueError(f"a row has neither 'nfe' nor 'nfe_per_plan': {sorted(row)[:12]}...")


#: task fields that make two rows different methods (beside the checkpoint and the spec's setting); not those in
#: which a method's validation and test rows differ (the split, the seed, the TTS prompt's seconds)
TASK_FIELDS = ("num_samples", "mode", "durations", "prompt_source", "replan_every", "rtg", "episodes", "env")


def method_key(row: dict) -> tuple:
    """What makes two rows the same method: the checkpoint, every setting field but the guidance and the steps
    (:func:`gf.evaluation.selection.setting_of`: solver, its options, precision, guide...) and the task fields
    :data:`TASK_FIELDS`. The seed is not in it (validation and test rows differ in it)."""
    from gf.evaluation.selection import setting_of

    setting = tuple((k, v) for k, v in setting_of(row) if k not in ("guidance", "steps"))
    return (row.get("checkpoint"), setting, tuple((k, _plain(row.get(k))) for k in TASK_FIELDS))


def _plain(v: Any) -> Any:
    return json.dumps(v, sort_keys=True) if isinstance(v, (list, dict)) else v


def _field(key: tuple, name: str) -> Any:
    return dict(key[1]).get(name)


def _w_order(w: Any) -> tuple:
    """Ties go to the lower weight: numbers by value, then schedules and part weights by their spec."""
    try:
        return (0, float(w), "")
    except (TypeError, ValueError):
        return (1, 0.0, str(w))


def label_of(key: tuple, names: list[tuple[str, str]], row: dict | None = None) -> str:
    """``run, solver [T], CFG | auto (guide)``; ``names`` (pattern, label) name checkpoints and guides: the first
    pattern in the path, and for a guide the first one that is not also in the model's path."""
    ckpt, guide = key[0], _field(key, "guide")
    solver, temp = _field(key, "solver"), _field(key, "temperature")

    def name(value: Any, unlike: Any = None) -> str | None:
        hits = [label for p, label in names if value is not None and p in str(value)]
        own = [label for p, label in names if value is not None and p in str(value) and p not in str(unlike or "")]
        return (own or hits or [None])[0]

    run = name(ckpt) or (Path(str(ckpt)).parent.parent.name if ckpt else "?")
    how = str(solver) + (f" T{temp:g}" if isinstance(temp, (int, float)) else "")
    where = (row or {}).get("guide_checkpoint")
    guidance = "CFG" if guide is None else f"auto ({name(where, ckpt) or name(guide) or str(guide)[:8]})"
    return f"{run}, {how}, {guidance}"


def _better(a: float, b: float, minimize: bool) -> bool:
    return a < b if minimize else a > b


def _index(rows: list[dict], what: str) -> dict[tuple, dict]:
    """``(method, NFE, guidance) -> row``; two rows of one cell (e.g. two seeds in one table) are an error."""
    out: dict[tuple, dict] = {}
    for r in rows:
        k = (method_key(r), nfe_of(r), str(r.get("guidance")))
        if k in out:
            raise ValueError(f"the {what} rows hold two rows of {r.get('checkpoint')} at NFE {k[1]:g}, w "
                             f"{r.get('guidance')} with the same setting (seeds {out[k].get('seed')} and "
                             f"{r.get('seed')}?): give tables with one row per setting")
        out[k] = r
    return out


def best_per_nfe(select: list[dict], report: list[dict], metric: str, minimize: bool) -> list[dict]:
    """Per method and NFE: the ``select`` row with the best ``metric`` (ties: the lower ``w``), and the ``report`` row
    of the same method, NFE and guidance (a ``ValueError`` naming the setting when ``report`` lacks it)."""
    chosen: dict[tuple, dict] = {}
    for r in _index(select, "selection").values():
        v = r.get(metric)
        if v is None or (isinstance(v, float) and math.isnan(v)):
            continue
        k = (method_key(r), nfe_of(r))
        old = chosen.get(k)
        if old is None or _better(float(v), float(old[metric]), minimize) or (
                float(v) == float(old[metric]) and _w_order(r.get("guidance")) < _w_order(old.get("guidance"))):
            chosen[k] = r
    index = _index(report, "report") if report is not select else _index(select, "selection")
    out = []
    for (key, nfe), r in sorted(chosen.items(), key=lambda kv: (str(kv[0][0]), str(kv[0][0][1]), kv[0][1])):
        hit = index.get((key, nfe, str(r.get("guidance"))))
        if hit is None:
            raise ValueError(f"the report rows have no row of {key[0]} at NFE {nfe:g}, w {r.get('guidance')} (the "
                             "setting chosen on the selection rows): evaluate it there first")
        out.append({"key": key, "nfe": nfe, "w": r.get("guidance"), "selected_on": r.get(metric), "row": hit})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", nargs="+", required=True, help="result tables (.json) to report")
    ap.add_argument("--val", nargs="+", default=None, help="result tables to choose w on (default: --rows)")
    ap.add_argument("--metric", required=True)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--minimize", action="store_true")
    g.add_argument("--maximize", action="store_true")
    ap.add_argument("--name", action="append", default=[], metavar="PATTERN=LABEL")
    ap.add_argument("--out", required=True, help="output prefix")
    args = ap.parse_args(argv)
    names = []
    for item in args.name:
        pattern, eq, label = item.rpartition("=")
        if not eq or not pattern:
            raise SystemExit(f"--name {item!r}: expected PATTERN=LABEL")
        names.append((pattern, label))
    report = load(args.rows)
    select = load(args.val) if args.val else report
    best = best_per_nfe(select, report, args.metric, args.minimize)
    if not best:
        raise SystemExit(f"no rows with a value of {args.metric!r}")
    se = args.metric[:-5] + "_se" if args.metric.endswith("_mean") else args.metric + "_se"  # return_mean -> return_se
    table = []
    for b in best:
        r = b["row"]
        table.append({"method": label_of(b["key"], names, r), "nfe": b["nfe"], "w": b["w"], args.metric: r.get(args.metric),
                      se: r.get(se), "selected_on": "val" if args.val else "same rows",
                      "selection_value": b["selected_on"], "checkpoint": r.get("checkpoint"), "guide": r.get("guide"),
                      "guide_checkpoint": r.get("guide_checkpoint"),
                      "ms_per_plan": r.get("ms_per_plan"), "rtf": r.get("rtf"), "forwards": r.get("net_forwards",
                      r.get("forwards_per_plan"))})
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_table(table, out)
    print(f"| method | NFE | w | {args.metric} |\n|---|---|---|---|")
    for t in table:
        v, s = t[args.metric], t[se]
        val = "-" if v is None else (f"{v:.4g}" + (f" ± {s:.2g}" if isinstance(s, (int, float)) else ""))
        print(f"| {t['method']} | {t['nfe']:g} | {t['w']} | {val} |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for m in dict.fromkeys(t["method"] for t in table):
        pts = sorted((t["nfe"], t[args.metric]) for t in table if t["method"] == m and t[args.metric] is not None)
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=m)
    ax.set_xscale("log")
    ax.set_xlabel("NFE")
    ax.set_ylabel(args.metric + (" (lower is better)" if args.minimize else " (higher is better)"))
    ax.set_title("best w per NFE" + (" (chosen on validation)" if args.val else ""), fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(Path(str(out) + ".png"), dpi=120)
    plt.close(fig)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
