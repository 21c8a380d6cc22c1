"""The planner study's tables (tools/rl_planner.sh), from the rows under results/rl/planner/ alone.

    python tools/rl_planner_table.py outloss --methods flow flow_cs x1_ot x1_cs v_ot ddpm_v --seed 0
    python tools/rl_planner_table.py seeds --flow v_ot --baseline ddpm_v --seeds 0 1 2 3 4
    python tools/rl_planner_table.py onestep --seed 0

``outloss``: per method (one training seed), the best validation cell of each sampler family (deterministic:
``euler`` / ``ddim``; stochastic: ``ancestral`` = ``ddpm``) and the run's chosen setting on the test episodes.

``seeds``: per training seed, the setting chosen on that checkpoint's own validation rows (:func:`gf.select`'s rule
on one run) and its test return; the flow at its chosen K (<= 10 NFE) against the baseline at K = 100 (and at its
chosen K = 10) with each seed's (w, T) from its K = 10 sweep; mean +- s.e. over seeds, the one-sided 95% lower
bound of the difference of means (Welch), and the worst flow seed against the baseline's median seed.

``onestep``: the one-step planner (``meanflow``) at each number of jumps (its best w per jump count on validation)
beside the flows' and the autoguided flow's chosen settings and DDPM-v at its chosen K = 10 and at K = 100 (the
same (w, T)), on one training seed's test episodes, with NFE and milliseconds per plan.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from gf.evaluation.selection import mean_se, read_rows, report, select  # noqa: E402

METRIC = "normalized_return_mean"
DET = ("euler", "ddim")
STOCH = ("ancestral", "ddpm")
NAMES = {"flow": "velocity, FM-OT (the paper's)", "flow_cs": "velocity, FM-CS", "x1_ot": "x1 (data), FM-OT",
         "x1_cs": "x1 (data), FM-CS", "v_ot": "v, FM-OT", "ddpm_v": "DDPM-v (200-knot cosine, v)",
         "v_ot_auto": "v, FM-OT, autoguided (guide: its step-2000 or -6000 checkpoint, chosen on validation)",
         "flow_auto": "velocity, FM-OT, autoguided by its step-2000 checkpoint",
         "meanflow": "MeanFlow (average velocity, FM-OT), one-step planner"}


def _rows(root: str, kind: str, method: str, seed: int) -> list[dict]:
    path = os.path.join(root, kind, f"{method}_s{seed}.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no {kind} rows of {method} seed {seed} (bash tools/rl_planner.sh {kind})")
    return read_rows([path])


def choose(rows: list[dict], solvers=None):
    """The best cell of one run's validation rows (restricted to ``solvers``)."""
    keep = (lambda r: r["solver"] in solvers) if solvers else None
    rows = [r for r in rows if keep is None or keep(r)]
    if not rows:
        return None
    (c,) = select({0: rows}, METRIC, maximize=True)
    return c


def _label(setting: dict) -> str:
    t = setting.get("temperature")
    return f"{setting['solver']} K {setting['steps']}, w {setting['guidance']:g}" + (f", T {t:g}" if t else "")


def _lengths(row: dict) -> str:
    return f"{row['mean_length']:.0f}"


def outloss(a) -> dict:
    lines = ["| output, path | deterministic (val) | stochastic (val) | chosen setting | test return (length) |",
             "| --- | --- | --- | --- | --- |"]
    out = {}
    for m in a.methods:
        try:
            val = _rows(a.root, "val", m, a.seed)
        except FileNotFoundError as e:
            print(f"skip {m}: {e}", file=sys.stderr)
            continue
        det, sto, best = choose(val, DET), choose(val, STOCH), choose(val)
        test = None
        try:
            rep = report(best, {0: _rows(a.root, "test", m, a.seed)}, METRIC)
            test = rep.rows[0]
        except (FileNotFoundError, LookupError) as e:
            print(f"{m}: no test row yet ({e})", file=sys.stderr)
        cell = lambda c: "-" if c is None else f"{c.validation_mean:.3f} ({_label(c.setting)})"  # noqa: E731
        ttxt = "-" if test is None else f"{test[METRIC]:.3f} +- {test['normalized_return_se']:.3f} ({_lengths(test)})"
        lines.append(f"| {NAMES.get(m, m)} | {cell(det)} | {cell(sto)} | {_label(best.setting)} | {ttxt} |")
        out[m] = {"deterministic": None if det is None else {"setting": det.setting, "val": det.validation_mean},
                  "stochastic": None if sto is None else {"setting": sto.setting, "val": sto.validation_mean},
                  "chosen": best.setting, "chosen_val": best.validation_mean,
                  "test": None if test is None else {k: test[k] for k in (METRIC, "normalized_return_se",
                                                                          "mean_length", "lengths", "nfe_per_plan")}}
    return {"lines": lines, "methods": out}


def welch_lower(a: list[float], b: list[float], level: float = 0.95) -> tuple[float, float]:
    """The one-sided ``level`` lower bound of ``mean(a) - mean(b)`` (Welch's t, unequal variances) and its df."""
    from scipy.stats import t as student

    ma, sa = mean_se(a)
    mb, sb = mean_se(b)
    se = math.sqrt(sa ** 2 + sb ** 2)
    df = se ** 4 / (sa ** 4 / (len(a) - 1) + sb ** 4 / (len(b) - 1))
    return ma - mb - student.ppf(level, df) * se, df


def seeds(a) -> dict:
    per = {}
    for s in a.seeds:
        fv, bv = _rows(a.root, "val", a.flow, s), _rows(a.root, "val", a.baseline, s)
        fc, bc = choose(fv), choose(bv)
        ft = report(fc, {0: _rows(a.root, "test", a.flow, s)}, METRIC).rows[0]
        btest = {0: _rows(a.root, "test", a.baseline, s)}
        b100 = report(bc, btest, METRIC, steps=100).rows[0]
        b10 = report(bc, btest, METRIC).rows[0]
        per[s] = {"flow_setting": fc.setting, "flow_val": fc.validation_mean, "flow": ft[METRIC],
                  "flow_se": ft["normalized_return_se"], "flow_length": ft["mean_length"],
                  "flow_ms": ft["ms_per_plan"], "flow_nfe": ft["nfe_per_plan"],
                  "base_setting": bc.setting, "base_val": bc.validation_mean,
                  "base100": b100[METRIC], "base100_se": b100["normalized_return_se"],
                  "base100_length": b100["mean_length"], "base100_ms": b100["ms_per_plan"],
                  "base10": b10[METRIC], "base10_se": b10["normalized_return_se"]}
    f = [p["flow"] for p in per.values()]
    b100 = [p["base100"] for p in per.values()]
    b10 = [p["base10"] for p in per.values()]
    lines = [f"| training seed | flow ({NAMES.get(a.flow, a.flow)}) setting | flow test | baseline setting "
             "(K = 10 sweep) | baseline K = 100 test | baseline K = 10 test |", "| --- | --- | --- | --- | --- | --- |"]
    for s, p in per.items():
        lines.append(f"| {s} | {_label(p['flow_setting'])} | {p['flow']:.3f} +- {p['flow_se']:.3f} "
                     f"({p['flow_length']:.0f}) | {_label(p['base_setting'])} | {p['base100']:.3f} +- "
                     f"{p['base100_se']:.3f} ({p['base100_length']:.0f}) | {p['base10']:.3f} +- {p['base10_se']:.3f} |")
    summary = {"seeds": list(per)}
    for name, v in (("flow", f), ("base100", b100), ("base10", b10)):
        m, se = mean_se(v)
        summary[name] = {"mean": m, "se": se}
    lines.append(f"| mean +- s.e. | | {summary['flow']['mean']:.3f} +- {summary['flow']['se']:.3f} | | "
                 f"{summary['base100']['mean']:.3f} +- {summary['base100']['se']:.3f} | "
                 f"{summary['base10']['mean']:.3f} +- {summary['base10']['se']:.3f} |")
    if len(per) > 1:
        lo, df = welch_lower(f, b100)
        lo10, df10 = welch_lower(f, b10)
        summary.update(diff_k100=summary["flow"]["mean"] - summary["base100"]["mean"], lower95_k100=lo, df_k100=df,
                       diff_k10=summary["flow"]["mean"] - summary["base10"]["mean"], lower95_k10=lo10, df_k10=df10)
        med = sorted(b100)[len(b100) // 2] if len(b100) % 2 else sum(sorted(b100)[len(b100) // 2 - 1:][:2]) / 2
        summary.update(worst_flow_seed=min(f), baseline_median_seed_k100=med, worst_beats_median=min(f) >= med)
        lines += ["", f"flow - baseline K = 100: {summary['diff_k100']:+.3f}, one-sided 95% lower bound {lo:+.3f} "
                      f"(Welch, df {df:.1f}); against K = 10: {summary['diff_k10']:+.3f}, bound {lo10:+.3f}.",
                  f"worst flow seed {min(f):.3f} against the baseline's median seed at K = 100 {med:.3f}."]
    return {"lines": lines, "per_seed": per, "summary": summary}


def onestep(a) -> dict:
    """The one-step planner per jump count against the other planners' chosen cells (one training seed)."""
    entries = []  # (label, method, chosen validation cell, test overrides)
    per_jumps = select({0: _rows(a.root, "val", "meanflow", a.seed)}, METRIC, maximize=True, group_by=("steps",))
    for c in sorted(per_jumps, key=lambda c: int(c.group["steps"])):
        k = int(c.group["steps"])
        entries.append((f"MeanFlow, {k} jump{'s' if k > 1 else ''}", "meanflow", c, {}))
    for m in a.methods:
        if m in ("meanflow", a.baseline):
            continue
        try:
            entries.append((NAMES.get(m, m), m, choose(_rows(a.root, "val", m, a.seed)), {}))
        except FileNotFoundError as e:
            print(f"skip {m}: {e}", file=sys.stderr)
    bc = choose(_rows(a.root, "val", a.baseline, a.seed))
    entries.append((f"{NAMES.get(a.baseline, a.baseline)}, chosen K", a.baseline, bc, {}))
    entries.append((f"{NAMES.get(a.baseline, a.baseline)}, K = 100", a.baseline, bc, {"steps": 100}))
    lines = ["| planner | setting (chosen on validation) | NFE per plan | validation | test return (length) | ms per plan |",
             "| --- | --- | --- | --- | --- | --- |"]
    out = []
    for label, m, cell, over in entries:
        try:
            t = report(cell, {0: _rows(a.root, "test", m, a.seed)}, METRIC, **over).rows[0]
        except (FileNotFoundError, ValueError) as e:  # MissingCell is a ValueError
            print(f"{label}: no test row ({e})", file=sys.stderr)
            continue
        setting = dict(cell.fields(), **over)  # a jump count's choice holds its steps in its group
        lines.append(f"| {label} | {_label(setting)} | {t['nfe_per_plan']:g} | {cell.validation_mean:.3f} | "
                     f"{t[METRIC]:.3f} +- {t['normalized_return_se']:.3f} ({_lengths(t)}) | {t['ms_per_plan']:.0f} |")
        out.append({"planner": label, "method": m, "setting": setting, "val": cell.validation_mean,
                    **{k: t[k] for k in (METRIC, "normalized_return_se", "mean_length", "nfe_per_plan",
                                         "ms_per_plan")}})
    return {"lines": lines, "rows": out, "seed": a.seed}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("what", choices=["outloss", "seeds", "onestep"])
    p.add_argument("--root", default="results/rl/planner")
    p.add_argument("--methods", nargs="+", default=list(NAMES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--flow", default="v_ot")
    p.add_argument("--baseline", default="ddpm_v")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    a = p.parse_args(argv)
    res = {"outloss": outloss, "seeds": seeds, "onestep": onestep}[a.what](a)
    name = os.path.join(a.root, {"outloss": "outloss", "seeds": f"seeds_{a.flow}_vs_{a.baseline}",
                                 "onestep": f"onestep_s{a.seed}"}[a.what])
    with open(name + ".md", "w") as fh:
        fh.write("\n".join(res["lines"]) + "\n")
    with open(name + ".json", "w") as fh:
        json.dump({k: v for k, v in res.items() if k != "lines"}, fh, indent=1, default=str)
    print("\n".join(res["lines"]))


if __name__ == "__main__":
    main()
