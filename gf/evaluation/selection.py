"""Settings chosen on validation rows and reported on test rows, over training seeds: ``gf select``.

The rows are result-table rows (what ``gf evaluate`` writes). Three words:

* a **setting** is how a row sampled: every field of the spec (:func:`gf.sampling.spec_field_names`: the solver,
  steps, guidance, precision, noise std and every sampler option, ``time_grid`` included, a row without it being on
  the uniform grid: :func:`gf.sampling.row_value`) except ``seed``. The seed is never chosen: it is the split's
  episodes or noise. How rows tell the splits apart: RL, the episode seed (1 validation, 0 test:
  ``tools/rl_compare.py``); TTS, the ``split`` field (``val``: training speakers' held-out sentences, ``test``);
  images, the sampling seed or the ``reference`` set the FID is taken against -- separate tables, or ``where``;
* a **run** is one trained model (a training seed): rows come as ``{run: rows}``, validation and test rows of a run
  under the same name (the CLI names a run by its rows' ``weights_sha256``);
* a **group** is what one choice is made for, the values of the ``group_by`` fields (``("solver", "steps")``: a
  setting per sampler and step count; ``("steps",)``: the sampler too is chosen).

The rule (:func:`select`): in each group, among the settings measured on every run (``every_run``: of the
mapping, or only those runs with rows in the group), the one whose metric **averaged over the runs** is best;
a tie goes to the setting seen first (the first run's row order). :func:`report` looks the chosen setting up in
each run's test rows and gives the test metric as mean +- standard error over the runs (each run's value is its
row's metric, e.g. a mean over episodes); a run without the cell, or with two rows of it, is an error naming the
cell. :func:`nearest` carries a choice to a value that was not validated (RL: the K nearest in log K).

``where`` keeps the rows whose fields have the given values (``{"seed": 1, "replan_every": 4}``): how a caller
tells its validation rows from its test rows when one table holds both, and which task settings it selects for.

The command::

    gf select --val results/tts/val/text-only_w,results/tts/val/text-only_ancestral_w \\
              --test results/tts/espeak_cpu_text-only --metric wer --minimize --group-by mode,solver --out sel

prints the choices (and their test values) with :func:`gf.evaluation.table.format_table` and writes them with
:func:`gf.evaluation.table.write_table`; ``--print guidance`` prints only the chosen values, for scripts. A run is
a ``weights_sha256`` (``--run-by``), a candidate a setting measured on every run with rows in its group, and
``--ckpt`` keeps only the rows of a checkpoint's weights (a table that also holds a run trained before at the same
path).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

__all__ = ["Choice", "Cell", "Reported", "MissingCell", "setting_fields", "setting_of", "setting_label", "mean_se",
           "cells", "select", "report", "nearest", "read_rows", "runs_by", "weights_of", "select_main",
           "select_parser"]

#: spec fields that are never a setting: the seed is the split (episodes, noise), not something to choose
NOT_SETTINGS = ("seed",)

Where = Mapping[str, Any] | Callable[[Mapping[str, Any]], bool] | None


class MissingCell(ValueError):
    """A cell that the selection or the report needs is not in the rows (the message names it)."""


def setting_fields() -> tuple[str, ...]:
    """The fields of a setting: every spec field (:func:`gf.sampling.spec_field_names`, from the sampler registry,
    so a new sampler option is one) but the seed."""
    from gf.sampling import spec_field_names

    return tuple(f for f in spec_field_names() if f not in NOT_SETTINGS)


def setting_of(row: Mapping[str, Any], fields: Sequence[str] | None = None) -> tuple[tuple[str, Any], ...]:
    """``row``'s setting as ``((field, value), ...)`` over :func:`setting_fields` (or ``fields``): each option's row
    default where the row lacks it (``time_grid``: uniform), ``None`` for options its sampler does not read."""
    from gf.sampling import row_value

    return tuple((f, _hashable(row_value(row, f))) for f in (fields or setting_fields()))


def setting_label(setting: Mapping[str, Any] | Iterable[tuple[str, Any]]) -> str:
    """``solver=euler steps=10 guidance=1.5 ...``: the fields that have a value (for messages)."""
    items = setting.items() if isinstance(setting, Mapping) else setting
    return " ".join(f"{k}={v}" for k, v in items if v is not None)


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """The mean and its standard error ``sqrt(sum (v - mean)^2 / (n - 1) / n)`` (NaN for one value)."""
    n = len(values)
    if n == 0:
        raise ValueError("mean_se of no values")
    m = sum(values) / n
    se = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1) / n) if n > 1 else float("nan")
    return m, se


def _hashable(value: Any) -> Any:
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


def _where(where: Where) -> Callable[[Mapping[str, Any]], bool]:
    if where is None:
        return lambda row: True
    if callable(where):
        return where
    from gf.sampling import row_value

    items = list(where.items())
    return lambda row: all(_same(row_value(row, k), v) for k, v in items)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, str) != isinstance(b, str):
        return str(a) == str(b)
    return a == b


# --- cells: a setting's rows over the runs ----------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Cell:
    """One setting's rows (with the values of the ``by`` fields outside the setting), one per run that measured it,
    in the runs' order."""

    setting: dict
    rows: dict  # run -> row
    by: dict = field(default_factory=dict)  # the values of the fields outside the setting that tell cells apart

    def values(self, metric: str) -> list[float]:
        return [_metric(r, metric) for r in self.rows.values()]

    def mean_se(self, metric: str) -> tuple[float, float]:
        return mean_se(self.values(metric))


def _metric(row: Mapping[str, Any], metric: str) -> float:
    if metric not in row:
        numeric = [k for k, v in row.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        raise KeyError(f"a row of {setting_label(setting_of(row))} has no metric {metric!r} (its numeric fields: "
                       f"{', '.join(numeric)})")
    value = row[metric]
    return float("nan") if value is None else float(value)


def cells(runs: Mapping[Any, Sequence[Mapping[str, Any]]], *, where: Where = None, by: Sequence[str] = ()) -> list[Cell]:
    """Every setting of ``runs``' rows (those ``where`` keeps) as a :class:`Cell`, told apart also by the ``by``
    fields outside the setting (a task's ``mode``), in the order first seen (the first run's rows first). Two rows
    of one run in one cell from different code (``code_sha``: a table keeps the rows of an earlier code when a
    resumed run measures the cell again) give the later one, or the one that records its code; two from the same
    code are an error naming the cell and the fields they differ in (a task setting that the caller must pick with
    ``where`` or ``by``)."""
    from gf.sampling import row_value

    keep = _where(where)
    fields = setting_fields()
    extra = tuple(b for b in by if b not in fields)
    found: dict[tuple, dict] = {}
    for run, rows in runs.items():
        for row in rows:
            if not keep(row):
                continue
            key = (setting_of(row, fields), tuple((b, _hashable(row_value(row, b))) for b in extra))
            per_run = found.setdefault(key, {})
            if run in per_run:
                other = per_run[run]
                if other.get("code_sha") != row.get("code_sha"):  # one measured again by newer code (a table
                    if row.get("code_sha") or not other.get("code_sha"):  # keeps the earlier row): take the later
                        per_run[run] = row                            # row, or the one that records its code
                    continue
                differ = [k for k in dict.fromkeys([*other, *row]) if k not in ("cell_key", "reused")
                          and other.get(k) != row.get(k) and not isinstance(row.get(k, other.get(k)), (list, dict))]
                raise ValueError(f"run {run} has two rows of {setting_label(key[0] + key[1])}: they differ in "
                                 f"{', '.join(differ[:8]) or 'nothing'}; keep one with where / --where")
            per_run[run] = row
    return [Cell(dict(s), rows, dict(b)) for (s, b), rows in found.items()]


# --- selection ----------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Choice:
    """The setting chosen for one group (:func:`select`)."""

    group: dict
    setting: dict
    metric: str
    maximize: bool
    validation_mean: float
    validation_se: float
    validation_per_run: dict = field(default_factory=dict)  # run -> the run's validation value
    candidates: int = 0  # the settings compared (measured on every run)

    @property
    def runs(self) -> tuple:
        return tuple(self.validation_per_run)

    def fields(self) -> dict:
        """The group's and the setting's fields (the group's first)."""
        return {**self.group, **{k: v for k, v in self.setting.items() if k not in self.group}}


def _better(a: float, b: float, maximize: bool) -> bool:
    """Whether ``a`` is strictly better than ``b`` (NaN is never better; any number beats NaN)."""
    if math.isnan(a):
        return False
    if math.isnan(b):
        return True
    return a > b if maximize else a < b


def select(runs: Mapping[Any, Sequence[Mapping[str, Any]]], metric: str, *, maximize: bool = True,
           group_by: Sequence[str] = (), where: Where = None, every_run: bool = True,
           missing: str = "error") -> list[Choice]:
    """The best setting per group of the validation rows ``runs`` (``{run: rows}``), by ``metric`` averaged over
    the runs (module docstring). A candidate is a setting measured on every run of ``runs`` (``every_run``) or on
    every run with rows in its group (``every_run=False``). A group without one is an error naming it
    (``missing="skip"`` leaves it out). Choices come in the order their groups are first seen."""
    if missing not in ("error", "skip"):
        raise ValueError(f"missing must be 'error' or 'skip', got {missing!r}")
    group_by = tuple(group_by)
    groups: dict[tuple, list[Cell]] = {}
    for cell in cells(runs, where=where, by=group_by):
        values = {**cell.setting, **cell.by}
        groups.setdefault(tuple((g, values[g]) for g in group_by), []).append(cell)
    chosen = []
    for key, group in groups.items():
        expected = list(runs) if every_run else [r for r in runs if any(r in c.rows for c in group)]
        complete = [c for c in group if len(c.rows) == len(expected)]
        if not complete:
            if missing == "skip":
                continue
            have = {r: sum(r in c.rows for c in group) for r in expected}
            raise MissingCell(f"{setting_label(key) or 'the rows'}: no setting measured on every run "
                              f"({', '.join(f'run {r}: {n} settings' for r, n in have.items())})")
        best, best_mean = None, float("nan")
        for c in complete:
            c_mean = sum(c.values(metric)) / len(c.rows)
            if best is None or _better(c_mean, best_mean, maximize):
                best, best_mean = c, c_mean
        values = {r: _metric(best.rows[r], metric) for r in expected}
        mean, se = mean_se(list(values.values()))
        chosen.append(Choice(group=dict(key), setting=dict(best.setting), metric=metric, maximize=maximize,
                             validation_mean=mean, validation_se=se, validation_per_run=values,
                             candidates=len(complete)))
    return chosen


def nearest(choices: Sequence[Any], field_name: str, value: float, *, log: bool = True, where: Where = None):
    """The choice (a :class:`Choice` or a mapping with ``field_name``) made at the value of ``field_name`` nearest
    ``value`` (in log scale with ``log``; a tie goes to the first), among those ``where`` keeps; ``None`` when there
    is none. How a setting chosen at the validated step counts reaches a step count that was not validated."""
    keep = _where(where)
    own = [c for c in choices if keep(c.fields() if isinstance(c, Choice) else c)]
    if not own:
        return None

    def at(c):
        v = (c.fields() if isinstance(c, Choice) else c)[field_name]
        return abs(math.log(v) - math.log(value)) if log else abs(v - value)

    return min(own, key=at)


# --- report -------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Reported:
    """A setting's test cells over the runs (:func:`report`)."""

    setting: dict
    metric: str
    mean: float
    se: float
    per_run: dict  # run -> the run's test value
    rows: dict  # run -> its test row


def report(setting: Choice | Mapping[str, Any], test: Mapping[Any, Sequence[Mapping[str, Any]]], metric: str, *,
           where: Where = None, runs: Sequence[Any] | None = None, **override: Any) -> Reported:
    """The test rows of ``setting`` (a :class:`Choice`: its setting and its group's fields; or a mapping of fields:
    a partial setting matches on the fields it names) in each run, with ``override`` replacing fields (``steps=100``: the setting
    chosen at another K), and the metric's mean +- s.e. over the runs. The runs are ``runs``, else the choice's
    validation runs, else every run of ``test``. A run without the cell, or with two rows that match, is a
    :class:`MissingCell` / ``ValueError`` naming the cell."""
    from gf.sampling import row_value

    if isinstance(setting, Choice):
        runs = runs if runs is not None else setting.runs
        setting = setting.fields()
    want = {**dict(setting), **override}
    runs = list(runs if runs is not None else test)
    keep = _where(where)
    found = {}
    for run in runs:
        match = [r for r in test.get(run, ()) if keep(r) and
                 all(_same(_hashable(row_value(r, k)), _hashable(v)) for k, v in want.items())]
        if not match:
            raise MissingCell(f"no test row of {setting_label(want)} in run {run}")
        if len(match) > 1:
            differ = [k for k in setting_fields() if len({str(row_value(r, k)) for r in match}) > 1]
            raise ValueError(f"run {run} has {len(match)} test rows of {setting_label(want)}"
                             + (f" (they differ in {', '.join(differ)}: name it)" if differ else
                                "; keep one with where / --where"))
        found[run] = match[0]
    values = {run: _metric(row, metric) for run, row in found.items()}
    mean, se = mean_se(list(values.values()))
    return Reported(setting=want, metric=metric, mean=mean, se=se, per_run=values, rows=found)


# --- the command ----------------------------------------------------------------------------------------------------

def read_rows(tables: Iterable[str | Path]) -> list[dict]:
    """The rows of result tables, each named ``PREFIX``, ``PREFIX.json`` or ``PREFIX.csv`` (its JSON is read)."""
    rows = []
    for t in tables:
        path = Path(t)
        if path.suffix == ".csv":
            path = path.with_suffix(".json")
        elif path.suffix != ".json":
            path = path.with_name(path.name + ".json")
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such result table")
        data = json.loads(path.read_text())
        if not isinstance(data, list):
            raise ValueError(f"{path}: expected a JSON list of rows, got {type(data).__name__}")
        rows += [dict(r, _table=str(path)) for r in data if isinstance(r, dict)]
    return rows


def runs_by(rows: Iterable[Mapping[str, Any]], run_field: str) -> dict[Any, list[dict]]:
    """``rows`` as ``{run: rows}``, a run being a value of ``run_field`` (in the order first seen)."""
    out: dict[Any, list[dict]] = {}
    for r in rows:
        out.setdefault(_hashable(r.get(run_field)), []).append(dict(r))
    return out


_WEIGHTS: dict[str, str] = {}


def weights_of(ckpt: str | Path) -> str:
    """The ``weights_sha256`` that ``gf evaluate`` writes in the rows of checkpoint ``ckpt`` (a file, or a run
    directory: its last checkpoint), computed as it does (:func:`gf.evaluation.provenance.provenance`); once per
    file and process."""
    from gf.checkpoint import resolve_checkpoint

    path = resolve_checkpoint(ckpt)
    key = str(path.resolve())
    if key not in _WEIGHTS:
        from gf.evaluation.provenance import provenance
        from gf.evaluation.sweep import load_module

        _WEIGHTS[key] = provenance(load_module(path, device="cpu"), path)["weights_sha256"]
    return _WEIGHTS[key]


def _check_split(rows: list[dict], kind: str) -> None:
    """Validation rows that name the test split (or test rows that name a validation or training split) are refused:
    the tables were passed the wrong way round."""
    bad = {"val": ("test",), "test": ("val", "validation", "train")}[kind]
    for r in rows:
        if r.get("split") in bad:
            raise ValueError(f"--{kind}: {r['_table']} holds rows of the {r['split']} split")


def _assignments(text: str | None, option: str) -> dict:
    out = {}
    for part in (p.strip() for p in (text or "").split(",") if p.strip()):
        if "=" not in part:
            raise ValueError(f"{option}: expected FIELD=VALUE[,FIELD=VALUE], got {part!r}")
        k, v = part.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v.strip()
    return out


def select_parser() -> argparse.ArgumentParser:
    from gf.parsing import OneLineArgumentParser

    p = OneLineArgumentParser(
        prog="gf select", description="Choose settings on validation rows, report them on test rows, over training "
        "seeds (mean +- s.e.): gf.evaluation.selection.")
    p.add_argument("--val", required=True, help="comma-separated validation tables (PREFIX[.json])")
    p.add_argument("--test", default=None, help="comma-separated test tables: report the choices there")
    p.add_argument("--metric", required=True, help="the row field to choose by (wer, fid, normalized_return_mean)")
    sense = p.add_mutually_exclusive_group(required=True)
    sense.add_argument("--maximize", dest="maximize", action="store_true", help="the higher the better (a return)")
    sense.add_argument("--minimize", dest="maximize", action="store_false", help="the lower the better (WER, FID)")
    p.add_argument("--group-by", default="", help="comma-separated fields to choose a setting for each value of "
                   "(method,steps; mode,solver); none: one choice")
    p.add_argument("--where", default=None, help="FIELD=VALUE[,...]: only these rows, validation and test "
                   "(replan_every=4, mode=text-only)")
    p.add_argument("--val-where", default=None, help="FIELD=VALUE[,...]: only these validation rows (seed=1)")
    p.add_argument("--test-where", default=None, help="FIELD=VALUE[,...]: only these test rows (seed=0)")
    p.add_argument("--ckpt", default=None, help="comma-separated checkpoints (or run directories): only the rows of "
                   "their weights (a table also holding rows of a run trained before at the same path)")
    p.add_argument("--run-by", default="weights_sha256",
                   help="the field naming a run (a training seed's model) in both tables (default weights_sha256)")
    p.add_argument("--skip-missing", action="store_true",
                   help="leave out groups without a complete setting and choices without test cells (default: error)")
    p.add_argument("--out", default=None, help="write the choices to PREFIX.csv and PREFIX.json")
    p.add_argument("--print", dest="print_fields", default=None,
                   help="print only these comma-separated fields of each choice, one line per group (for scripts)")
    return p


def _text(v: Any) -> str:
    return "-" if v is None else format(v, "g") if isinstance(v, float) else str(v)


def select_main(argv: Sequence[str]) -> list[dict]:
    """``gf select`` (module docstring): returns the rows it writes."""
    args = select_parser().parse_args(list(argv))
    group_by = [g.strip() for g in args.group_by.split(",") if g.strip()]
    both = _assignments(args.where, "--where")
    val_rows = read_rows(t.strip() for t in args.val.split(",") if t.strip())
    _check_split(val_rows, "val")
    weights = None
    if args.ckpt:
        weights = {weights_of(c.strip()) for c in args.ckpt.split(",") if c.strip()}
        val_rows = [r for r in val_rows if r.get("weights_sha256") in weights]
        if not val_rows:
            raise MissingCell(f"--val: no rows of the weights of --ckpt {args.ckpt} in {args.val}")
    test = None
    if args.test:
        test_rows = read_rows(t.strip() for t in args.test.split(",") if t.strip())
        _check_split(test_rows, "test")
        if weights is not None:
            test_rows = [r for r in test_rows if r.get("weights_sha256") in weights]
        shared = {r.get("cell_key") for r in val_rows} & {r.get("cell_key") for r in test_rows} - {None}
        if shared:
            raise ValueError(f"--val and --test share {len(shared)} rows: choose and report on different rows")
        test = runs_by(test_rows, args.run_by)
    missing = "skip" if args.skip_missing else "error"
    chosen = select(runs_by(val_rows, args.run_by), args.metric, maximize=args.maximize, group_by=group_by,
                    every_run=False, missing=missing, where={**both, **_assignments(args.val_where, "--val-where")})
    if not chosen:
        raise MissingCell(f"--val: no rows to choose from ({args.val}{', ' + args.where if args.where else ''})")
    test_where = {**both, **_assignments(args.test_where, "--test-where")}
    out = []
    for c in chosen:
        row = {**c.fields(), "metric": args.metric, "sense": "max" if c.maximize else "min",
               "validation_mean": c.validation_mean, "validation_se": c.validation_se, "runs": len(c.runs),
               "candidates": c.candidates, "validation_per_run": list(c.validation_per_run.values())}
        if test is not None:
            try:
                rep = report(c, test, args.metric, where=test_where)
            except MissingCell:
                if args.skip_missing:
                    continue
                raise
            row.update(test_mean=rep.mean, test_se=rep.se, test_per_run=list(rep.per_run.values()))
        row["run_ids"] = [str(r) for r in c.runs]
        out.append(row)
    if args.print_fields:
        names = [f.strip() for f in args.print_fields.split(",") if f.strip()]
        for row in out:
            unknown = [n for n in names if n not in row]
            if unknown:
                raise KeyError(f"--print: no field {', '.join(unknown)} (fields: {', '.join(row)})")
            print(" ".join(_text(row[n]) for n in names))
        return out
    from gf.evaluation.table import format_table, write_table

    shown = group_by + [f for f in setting_fields() if f not in group_by and any(r.get(f) is not None for r in out)]
    shown += ["validation_mean", "validation_se"] + (["test_mean", "test_se"] if test is not None else []) + ["runs"]
    print(format_table(out, shown))
    if args.out:
        csv_path, json_path = write_table(out, args.out)
        print(f"gf select: {json_path}", file=sys.stderr)
    return out
