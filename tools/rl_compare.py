#!/usr/bin/env python
"""The controlled planner comparison (results/README.md "Flow vs DDPM, controlled"): flow, DDPM-v and DDPM-eps on the
same net, data and training steps, 3 training seeds each, every method with the same sweeps; settings chosen on
validation episodes, numbers reported on other (test) episodes.

    python tools/rl_compare.py validate --k 10,100    # w x temperature x sampler on validation episodes
    python tools/rl_compare.py --methods flow validate --time-grid snr-cosine:200   # the same on another time grid
    python tools/rl_compare.py valtable --k 10         # the validation sweep as a markdown table (w across)
    python tools/rl_compare.py select                  # the best (w, T) per method, sampler and K (mean over seeds)
    python tools/rl_compare.py test --k 1,2,5,10,20,50,100   # the chosen settings on the test episodes
    python tools/rl_compare.py table                   # table, speedup at equal return, figure
    python tools/rl_compare.py curves --steps 2000,4000,8000,16000   # return vs training step at the best sampler
    python tools/rl_compare.py walker                  # walker2d-medium: the flow's K = 10, DDPM-v's K = 100

Runs: ``runs/d4rl/{RUN}`` for training seed 0 and ``{RUN}_s{S}`` for seed ``S`` (``tools/rl_results.sh compare_train``
trains them); the checkpoint of training step ``--step`` (default 16000). Episodes: validation episodes are
``gf evaluate --task rl --seed 1``, test episodes ``--seed 0`` (gf.seeds: disjoint starts). Replanning every
``--replan-every`` (default 4) env steps. Tables go to ``results/rl/compare/`` (``--out``); every
``gf evaluate`` call is ``--resume``d, so an interrupted run goes on where it stopped. A table may hold rows of an
earlier checkpoint at the same path (a run re-trained elsewhere); ``select``, ``valtable`` and ``table`` read only the
rows of the checkpoint that is there (:func:`run_rows`, by weights hash).

Selection (:mod:`gf.evaluation.selection`, keyed on every field of the spec but its seed): for each method, sampler
and K, the setting with the highest validation return averaged over the training seeds, among those measured on
every seed; the sampler per K is the best of those. A K that was not validated takes the setting of the nearest
validated K (in log K). ``validate --time-grid G`` sweeps on grid ``G`` (:mod:`gf.sampling.time_grids`;
``snr-cosine:200`` is DDPM-v's own noise levels on the flow's path) into ``val_<G>/``, a side table: selection
reads ``val/``, which holds the uniform grid (the paper's) only (the grid is part of a setting, so rows of two grids
never mix; the side folder keeps the other grid out of the choice). Reported: per method and K, the sampler and
setting chosen on validation, and its test return as mean +- standard error over the training seeds (each seed's
return is its mean over the test episodes), with the plan time. The speedup at equal return is the smallest flow K
whose mean test return reaches DDPM-v's best mean test return (over K), against that K of DDPM-v: the ratio of NFE
per plan and of ms per plan; and the same against the K = 100 cell of each DDPM-v sampler (Decision Diffuser's step
count), whichever K is DDPM-v's best.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gf.evaluation.selection import MissingCell, cells, nearest, report, weights_of  # noqa: E402
from gf.evaluation.selection import select as choose  # noqa: E402

#: method -> (run folder, its samplers: the deterministic one first)
METHODS = {
    "flow": ("hopper_medium_flow_cpu", ["euler", "ancestral", "sde"]),
    "ddpm_v": ("hopper_medium_diffusion_v_cpu", ["ddim", "ddpm", "sde"]),
    "ddpm_eps": ("hopper_medium_diffusion_cpu", ["ddim", "ddpm", "sde"]),
    "flow_ddpm_t": ("hopper_medium_flow_ddpmt_cpu", ["euler", "ancestral", "sde"]),
    "v_ot": ("hopper_medium_diffusion_v_ot_cpu", ["ddim", "ddpm", "sde"]),
}
LABELS = {"flow": "flow (FM-OT)", "ddpm_v": "DDPM-v", "ddpm_eps": "DDPM-eps",
          "flow_ddpm_t": "flow, DDPM-v's training side", "v_ot": "v-prediction on FM-OT"}
GUIDANCE = [1.0, 1.5, 2.0, 2.5, 3.0]
TEMPERATURES = [0.25, 0.5, 1.0]
VAL_SEED, TEST_SEED = 1, 0
METRIC = "normalized_return_mean"  # a row's mean over its episodes


def reads_temperature(solver: str) -> bool:
    """Whether ``solver`` reads ``temperature`` (the sampler registry says): the samplers swept over
    :data:`TEMPERATURES`."""
    from gf.sampling import reads

    return "temperature" in reads(solver)


def run_dir(method: str, seed: int, runs: Path) -> Path:
    base = METHODS[method][0]
    return runs / (base if seed == 0 else f"{base}_s{seed}")


def checkpoint(method: str, seed: int, step: int, runs: Path) -> Path:
    folder = run_dir(method, seed, runs) / "checkpoints"
    found = sorted(folder.glob(f"*-step={step}.ckpt"))
    if not found:
        raise FileNotFoundError(f"no step={step} checkpoint in {folder} (train it: tools/rl_results.sh compare_train)")
    return found[0]


def gf_evaluate(ckpt: Path, out: Path, *, seed: int, episodes: int, replan: int, guidance, solvers, temperatures,
                steps, time_grid: str | None = None, dry: bool = False) -> None:
    cmd = [sys.executable, "-m", "gf.cli", "evaluate", "--task", "rl", "--ckpt", str(ckpt), "--seed", str(seed),
           "--episodes", str(episodes), "--replan-every", str(replan), "--rtg", "0.8", "--noise-std", "1.0",
           "--guidance", ",".join(map(str, guidance)), "--solver", ",".join(solvers), "--steps",
           ",".join(map(str, steps)), "--out", str(out), "--resume", "--no-progress"]
    if temperatures and any(reads_temperature(s) for s in solvers):
        cmd += ["--temperature", ",".join(map(str, temperatures))]
    if time_grid is not None:
        cmd += ["--time-grid", time_grid]
    print(" ".join(cmd), flush=True)
    if not dry:
        subprocess.run(cmd, check=True)


def rows_of(path: Path) -> list[dict]:
    return json.loads(path.read_text()) if path.is_file() else []


def run_rows(args, kind: str, method: str, seed: int) -> list[dict]:
    """The rows of one run's table that belong to its checkpoint: a run re-trained at the same path (another machine,
    another try) appends rows of other weights to the same table. With the checkpoint here, its weights hash picks
    them; without it (committed rows, ``runs/`` not kept), the table must hold one checkpoint's rows."""
    path = table_path(args.out, kind, method, seed, args.step).with_suffix(".json")
    rows = rows_of(path)
    if not rows:
        return rows
    hashes = {r.get("weights_sha256") for r in rows}
    try:
        ckpt = checkpoint(method, seed, args.step, args.runs)
    except FileNotFoundError:
        if len(hashes) > 1:
            sys.exit(f"rl_compare: {path} holds rows of {len(hashes)} checkpoints and {method} seed {seed}'s "
                     f"step-{args.step} checkpoint is not in {args.runs} to say which are its own")
        return rows
    sha = weights_of(ckpt)
    return [r for r in rows if r.get("weights_sha256") == sha]


def table_path(out: Path, kind: str, method: str, seed: int, step: int) -> Path:
    return out / kind / f"{method}_s{seed}_step{step}"


# --- subcommands -------------------------------------------------------------------------------------------------

def validate(args) -> None:
    kind = _val_kind(args.time_grid)
    for method, seed in itertools.product(args.methods, args.seeds):
        ckpt = checkpoint(method, seed, args.step, args.runs)
        for solver in METHODS[method][1]:
            gf_evaluate(ckpt, table_path(args.out, kind, method, seed, args.step), seed=VAL_SEED,
                        episodes=args.val_episodes, replan=args.replan_every, guidance=GUIDANCE, solvers=[solver],
                        temperatures=TEMPERATURES if reads_temperature(solver) else None, steps=args.k,
                        time_grid=None if args.time_grid == "uniform" else args.time_grid, dry=args.dry_run)


def _val_kind(time_grid: str) -> str:
    return "val" if time_grid == "uniform" else f"val_{time_grid.replace(':', '')}"


def valtable(args) -> str:
    """The validation sweep of ``--k``'s first K as a markdown table: a row per method, sampler and T, a column per
    w. Each method uses those of ``--seeds`` whose validation rows are there (named in its ``seeds`` column): a cell
    is the mean +- s.e. over the validation episodes for one seed, the mean +- s.e. over those training seeds (each
    seed's mean over its episodes) for several. The best w of each row in bold, ``(not run)`` where a cell is
    missing for one of the row's seeds. Written to ``{out}/{kind}_table_K{K}_seeds{S}.md`` (``S``: the seeds asked
    for, e.g. ``seeds012``), so tables of other seed sets do not overwrite each other."""
    k = args.k[0]
    kind = _val_kind(args.time_grid)
    lines = ["| method | seeds | sampler | T | " + " | ".join(f"w = {w:g}" for w in GUIDANCE) + " |",
             "| --- | --- | --- | --- | " + " | ".join("---" for _ in GUIDANCE) + " |"]
    for method in args.methods:
        per_seed = {s: rows for s in args.seeds if (rows := run_rows(args, kind, method, s))}
        if not per_seed:
            continue
        seeds = ",".join(map(str, per_seed))
        swept = cells(per_seed, where={"steps": k, "replan_every": args.replan_every, "seed": VAL_SEED})
        for solver in METHODS[method][1]:
            for temp in (TEMPERATURES if reads_temperature(solver) else [None]):
                shown = {}
                for w in GUIDANCE:
                    found = [c for c in swept if c.setting["solver"] == solver and c.setting["guidance"] == w
                             and c.setting["temperature"] == temp]
                    if len(found) > 1:
                        sys.exit(f"rl_compare valtable: {method} {solver} K={k} w={w:g} T={temp} has "
                                 f"{len(found)} settings (they differ in a field the table does not show)")
                    if found and len(found[0].rows) == len(per_seed):
                        cell = found[0]
                        only = next(iter(cell.rows.values()))
                        shown[w] = ((only[METRIC], only["normalized_return_se"]) if len(per_seed) == 1
                                    else cell.mean_se(METRIC))
                if not shown:
                    continue
                best = max(shown, key=lambda w: shown[w][0])
                text = [("(not run)" if w not in shown else
                         (f"**{shown[w][0]:.3f} +- {shown[w][1]:.3f}**" if w == best else
                          f"{shown[w][0]:.3f} +- {shown[w][1]:.3f}")) for w in GUIDANCE]
                lines.append(f"| {LABELS[method]} | {seeds} | {solver} | {'-' if temp is None else f'{temp:g}'} | "
                             + " | ".join(text) + " |")
    table_md = "\n".join(lines) + "\n"
    path = args.out / f"{kind}_table_K{k}_seeds{''.join(map(str, args.seeds))}.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(table_md)
    print(table_md + f"rl_compare valtable: {path}")
    return table_md


def _validation(args, method: str):
    """Which validation rows a choice reads: the method's samplers, the replanning interval, the validation
    episodes."""
    samplers = METHODS[method][1]
    return lambda r: r["solver"] in samplers and r["replan_every"] == args.replan_every and r["seed"] == VAL_SEED


def select(args) -> dict:
    """Per method, sampler and K the setting chosen on validation (:func:`gf.evaluation.selection.select`, over the
    training seeds ``--seeds``), and per K the sampler chosen there (``method|best|K``: that sampler's entry) ->
    ``{out}/selected.json``."""
    chosen = {}
    for method in args.methods:
        runs = {s: run_rows(args, "val", method, s) for s in args.seeds}
        if not all(runs.values()):
            print(f"rl_compare select: no validation rows of {method} for every seed; skipped", file=sys.stderr)
            continue
        where = _validation(args, method)
        per = {(c.group["solver"], c.group["steps"]): c
               for c in choose(runs, METRIC, group_by=("solver", "steps"), where=where, missing="skip")}
        for solver in METHODS[method][1]:
            for k in sorted(k for s, k in per if s == solver):
                c = per[(solver, k)]
                chosen[f"{method}|{solver}|{k}"] = {
                    "method": method, "solver": solver, "steps": k, "guidance": c.setting["guidance"],
                    "temperature": c.setting["temperature"], "validation_return": c.validation_mean,
                    "candidates": c.candidates, "training_seeds": list(args.seeds), "setting": c.setting}
        # the best sampler per K on validation
        for c in sorted(choose(runs, METRIC, group_by=("steps",), where=where, missing="skip"),
                        key=lambda c: c.group["steps"]):
            own = chosen[f"{method}|{c.setting['solver']}|{c.group['steps']}"]
            chosen[f"{method}|best|{c.group['steps']}"] = {**own, "sampler_choice": "best on validation"}
    path = args.out / "selected.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(chosen, indent=1) + "\n")
    for c in chosen.values():
        if "sampler_choice" not in c:
            print(f"{c['method']:12s} {c['solver']:9s} K={c['steps']:<4d} w={c['guidance']:<4g} "
                  f"T={c['temperature'] if c['temperature'] is not None else '-'}  validation {c['validation_return']:.3f}")
    print(f"rl_compare select: {path}")
    return chosen


def _nearest(chosen: dict, method: str, solver: str, k: int) -> dict | None:
    """The setting chosen for ``method``'s ``solver`` at the validated K nearest ``k`` (in log K); ``solver="best"``:
    the sampler chosen on validation there, with its setting."""
    if solver == "best":
        return nearest(list(chosen.values()), "steps", k,
                       where=lambda c: c["method"] == method and bool(c.get("sampler_choice")))
    return nearest(list(chosen.values()), "steps", k,
                   where=lambda c: c["method"] == method and c["solver"] == solver and "sampler_choice" not in c)


def _grid(c: dict) -> str | None:
    """The time grid of a choice for gf evaluate (``None``: the uniform grid, gf evaluate's default)."""
    grid = _setting(c).get("time_grid")
    return None if grid in (None, "uniform") else grid


def _setting(c: dict) -> dict:
    """A choice's setting: every spec field but the seed (a selection written before they were recorded: its
    sampler, K, w and T, which then must name one test row)."""
    return c.get("setting") or {f: c[f] for f in ("solver", "steps", "guidance", "temperature")}


def test(args) -> None:
    chosen = json.loads((args.out / "selected.json").read_text())
    for method, seed in itertools.product(args.methods, args.seeds):
        ckpt = checkpoint(method, seed, args.step, args.runs)
        done = set()
        for solver in args.samplers or METHODS[method][1]:
            for k in args.k:
                c = _nearest(chosen, method, solver, k)
                if c is None or (c["solver"], k) in done:  # "best" may name a sampler also asked for by name
                    continue
                done.add((c["solver"], k))
                temps = [c["temperature"]] if c["temperature"] is not None else None
                gf_evaluate(ckpt, table_path(args.out, args.kind, method, seed, args.step), seed=TEST_SEED,
                            episodes=args.test_episodes, replan=args.replan_every, guidance=[c["guidance"]],
                            solvers=[c["solver"]], temperatures=temps, steps=[k], time_grid=_grid(c), dry=args.dry_run)


def table(args) -> list[dict]:
    chosen = json.loads((args.out / "selected.json").read_text())
    out_rows = []
    for method in args.methods:
        tables = {s: run_rows(args, args.kind, method, s) for s in args.seeds}
        for solver in METHODS[method][1] + ["best"]:
            for k in args.k:
                c = _nearest(chosen, method, solver, k)
                if c is None:
                    continue
                try:
                    found = report(_setting(c), tables, METRIC, steps=k,
                                   where={"replan_every": args.replan_every, "seed": TEST_SEED})
                except MissingCell:
                    continue
                seed_rows = list(found.rows.values())
                m, se = found.mean, found.se
                out_rows.append({"method": method, "label": LABELS[method], "sampler": solver,
                                 "solver": c["solver"], "steps": k, "nfe_per_plan": seed_rows[0]["nfe_per_plan"],
                                 "guidance": c["guidance"], "temperature": c["temperature"],
                                 "return_mean": m, "return_se": se, "seeds": len(seed_rows),
                                 "per_seed": [x["normalized_return_mean"] for x in seed_rows],
                                 "episode_se": [x["normalized_return_se"] for x in seed_rows],
                                 "ms_per_plan": sum(x["ms_per_plan"] for x in seed_rows) / len(seed_rows),
                                 "dataset_normalized_return": seed_rows[0]["dataset_normalized_return"],
                                 "episodes": seed_rows[0]["episodes"], "replan_every": args.replan_every,
                                 "step": args.step, "selected_on": _selected_on(c)})
    if not out_rows:
        sys.exit("rl_compare table: no test rows yet (run: rl_compare.py test)")
    from gf.evaluation.table import format_table, write_table

    prefix = args.out / f"table_{args.kind}_step{args.step}"
    write_table(out_rows, prefix)
    print(format_table(out_rows, ["label", "sampler", "solver", "steps", "guidance", "temperature", "return_mean",
                                  "return_se", "ms_per_plan"]))
    speed = speedup(out_rows)
    if speed:
        (args.out / f"speedup_{args.kind}_step{args.step}.json").write_text(json.dumps(speed, indent=1) + "\n")
        print(json.dumps(speed, indent=1))
    plot(out_rows, args.out / f"return_vs_nfe_{args.kind}_step{args.step}.png")
    return out_rows


def _selected_on(c: dict) -> str:
    """Where a chosen setting comes from: the validation episode seed, the training seeds (selections made before
    they were recorded say only the episodes) and the validated K."""
    seeds = c.get("training_seeds")
    of = f" of training seeds {','.join(map(str, seeds))}" if seeds else ""
    return f"validation episodes (episode seed {VAL_SEED}){of}, K={c['steps']}"


_SPEED_FIELDS = ("steps", "solver", "return_mean", "return_se", "nfe_per_plan", "ms_per_plan")


def _reaching(flow: list[dict], target: dict) -> dict:
    """The flow's fewest-NFE row whose mean return reaches ``target``'s, and the NFE and time ratios against it."""
    reach = next((r for r in flow if r["return_mean"] >= target["return_mean"]), None)
    if reach is None:
        return {"flow_reaching_it": None, "note": "no flow K reaches this mean return"}
    return {"flow_reaching_it": {k: reach[k] for k in _SPEED_FIELDS},
            "nfe_speedup": target["nfe_per_plan"] / reach["nfe_per_plan"],
            "time_speedup": target["ms_per_plan"] / reach["ms_per_plan"]}


def speedup(rows: list[dict]) -> dict | None:
    """From the table's rows: the smallest flow K reaching DDPM-v's best mean return (over K, with the sampler chosen
    on validation: the ``best`` rows), against DDPM-v's K (NFE and time ratios); and, for each DDPM-v sampler with a
    K = 100 row (Decision Diffuser's step count), the smallest flow K reaching that row."""
    best = [r for r in rows if r["sampler"] == "best"]
    diff = [r for r in best if r["method"] == "ddpm_v"]
    flow = sorted((r for r in best if r["method"] == "flow"), key=lambda r: r["nfe_per_plan"])
    if not diff or not flow:
        return None
    target = max(diff, key=lambda r: r["return_mean"])
    out = {"ddpm_v_best": {k: target[k] for k in _SPEED_FIELDS},
           "flow_best": {k: max(flow, key=lambda r: r["return_mean"])[k] for k in _SPEED_FIELDS[:4]}}
    out.update(_reaching(flow, target))
    k100 = {r["solver"]: {"ddpm_v": {k: r[k] for k in _SPEED_FIELDS}, **_reaching(flow, r)} for r in rows
            if r["method"] == "ddpm_v" and r["sampler"] != "best" and r["steps"] == 100}
    if k100:
        out["against_ddpm_v_k100"] = k100
    return out


def plot(rows: list[dict], path: Path) -> None:
    from gf.plotting import _mpl

    plt = _mpl()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    data = rows[0]["dataset_normalized_return"]
    for ax, which in zip(axes, ("best", "all")):
        for method in dict.fromkeys(r["method"] for r in rows):
            for sampler in (["best"] if which == "best" else METHODS[method][1]):
                sub = sorted((r for r in rows if r["method"] == method and r["sampler"] == sampler),
                             key=lambda r: r["nfe_per_plan"])
                if not sub:
                    continue
                label = LABELS[method] + ("" if which == "best" else f" {sampler}")
                ax.errorbar([r["nfe_per_plan"] for r in sub], [r["return_mean"] for r in sub],
                            yerr=[r["return_se"] for r in sub], marker="o", capsize=3, label=label)
        ax.axhline(data, color="gray", ls="--", lw=0.8, label="dataset average")
        ax.set_xscale("log")
        ax.set_xlabel("NFE per plan")
        ax.set_ylabel("normalized return (test episodes)")
        ax.set_title("best sampler per K (chosen on validation)" if which == "best" else "every sampler", fontsize=9)
        ax.legend(fontsize=6)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"rl_compare: {path}")


def curves(args) -> None:
    """Return vs training step for each method at its best sampler of ``--k`` (chosen on validation at ``--step``)."""
    chosen = json.loads((args.out / "selected.json").read_text())
    for method, seed in itertools.product(args.methods, args.seeds):
        k = args.k[0] if method.startswith("flow") else args.k[-1]
        c = _nearest(chosen, method, "best", k)
        if c is None:
            continue
        for step in args.steps:
            ckpt = checkpoint(method, seed, step, args.runs)
            temps = [c["temperature"]] if c["temperature"] is not None else None
            gf_evaluate(ckpt, args.out / "curves" / f"{method}_s{seed}", seed=TEST_SEED, episodes=args.test_episodes,
                        replan=args.replan_every, guidance=[c["guidance"]], solvers=[c["solver"]], temperatures=temps,
                        steps=[k], time_grid=_grid(c), dry=args.dry_run)


def walker(args) -> None:
    """walker2d-medium (made data): the flow's K = 10 cell and DDPM-v's K = 100 cell, each with the sampler and
    setting chosen on hopper's validation episodes (no walker2d-specific tuning), on walker2d's test episodes."""
    chosen = json.loads((args.out / "selected.json").read_text())
    for method, run, k in (("flow", "walker2d_medium_flow_cpu", 10), ("ddpm_v", "walker2d_medium_diffusion_v_cpu", 100)):
        c = _nearest(chosen, method, "best", k)
        if c is None:
            sys.exit(f"rl_compare walker: no selection for {method} (run select first)")
        folder = args.runs / run / "checkpoints"
        found = sorted(folder.glob(f"*-step={args.step}.ckpt"))
        if not found:
            raise FileNotFoundError(f"no step={args.step} checkpoint in {folder} (tools/rl_results.sh walker trains it)")
        temps = [c["temperature"]] if c["temperature"] is not None else None
        gf_evaluate(found[0], args.out / "walker" / method, seed=TEST_SEED, episodes=args.test_episodes,
                    replan=args.replan_every, guidance=[c["guidance"]], solvers=[c["solver"]], temperatures=temps,
                    steps=[k], time_grid=_grid(c), dry=args.dry_run)


def parse_args(argv=None) -> argparse.Namespace:
    """The command line, checked: ``--k`` / ``--steps`` as int lists, ``--time-grid`` as its canonical label."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=("validate", "valtable", "select", "test", "table", "curves", "walker"))
    p.add_argument("--methods", nargs="+", default=["flow", "ddpm_v", "ddpm_eps"], choices=sorted(METHODS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--step", type=int, default=16000, help="training step of the checkpoints (default 16000)")
    p.add_argument("--steps", default="2000,4000,8000,16000", help="curves: training steps")
    p.add_argument("--k", default="10", help="comma-separated sampling steps K")
    p.add_argument("--samplers", default=None,
                   help="test: comma-separated samplers (default: the method's); best: the one chosen on validation")
    p.add_argument("--replan-every", type=int, default=4)
    p.add_argument("--val-episodes", type=int, default=10)
    p.add_argument("--test-episodes", type=int, default=20)
    p.add_argument("--kind", default="test", help="test/table: the table family (test; test_replan1 ...)")
    p.add_argument("--time-grid", default="uniform",
                   help="validate, valtable: the samplers' time grid (gf.sampling.time_grids; default uniform, the paper's); another grid "
                        "writes a side table val_<grid>/ that select does not read")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "d4rl")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "rl" / "compare")
    p.add_argument("--dry-run", action="store_true", help="print the gf evaluate commands only")
    args = p.parse_args(argv)
    args.k = [int(v) for v in str(args.k).replace(" ", ",").split(",") if v]
    args.steps = [int(v) for v in args.steps.split(",") if v]
    args.samplers = args.samplers.split(",") if args.samplers else None
    from gf.sampling.time_grids import time_grid_label

    try:
        args.time_grid = time_grid_label(args.time_grid)
    except ValueError as e:
        p.error(f"--time-grid: {e}")
    if args.time_grid != "uniform" and args.command not in ("validate", "valtable"):
        p.error(f"--time-grid {args.time_grid} is for validate and valtable only (selection and test use the uniform "
                "grid)")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    {"validate": validate, "valtable": valtable, "select": select, "test": test, "table": table, "curves": curves,
     "walker": walker}[args.command](args)


if __name__ == "__main__":
    main()
