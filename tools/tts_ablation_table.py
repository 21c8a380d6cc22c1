"""The table of the TTS training levers (results/README.md "Training levers one at a time"), from the result tables
that ``bash tools/tts_results.sh ablate_wer`` writes and the learning curves of ``tools/tts_curve.py``.

For each lever: ``val/wer`` of the WER callback at ``--callback-step`` and the training's steps and wall minutes
(``curve_<lever>.json``; wall time is comparable between runs trained side by side on the same machine), the validation WERs
(``val_<lever>_<mode>.json``, Euler) and the test WERs (``test_<lever>_<mode>.json``, one column per solver) with
their floors, the best test WER over the solvers divided by its floor, and the continuation's speaker similarity
(own prompt / other voice) per solver. Writes
``{out}.csv`` / ``{out}.json`` (one row per lever) and prints the Markdown table.

    python tools/tts_ablation_table.py --levers reference min_frames no_join mask_70 --out results/tts/ablation/table
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gf.evaluation.table import write_table  # noqa: E402

MODES = ("text-only", "continuation")
SOLVERS = ("euler", "ancestral")


def load_rows(path: Path) -> list[dict]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no result table (run: LEVERS=... bash tools/tts_results.sh ablate_wer)")
    rows = json.loads(path.read_text())
    if not isinstance(rows, list) or not rows:
        raise ValueError(f"{path}: expected a non-empty JSON list of rows")
    return rows


def by_solver(rows: list[dict], path: Path) -> dict[str, dict]:
    """The row of each solver in one table (ablate_wer scores one guidance weight, so one row per solver)."""
    out: dict[str, dict] = {}
    for r in rows:
        if r.get("solver") in out:
            raise ValueError(f"{path}: two rows of solver {r['solver']!r}; one per solver expected")
        out[r.get("solver")] = r
    return out


def lever_row(folder: Path, lever: str, callback_step: int) -> dict:
    row: dict = {"lever": lever}
    curve = folder / f"curve_{lever}.json"
    if curve.is_file():
        points = json.loads(curve.read_text())
        hits = [c for c in points if c.get("step") == callback_step]
        row["callback_wer"] = hits[0]["val_wer"] if hits else None
        last = max(points, key=lambda c: c["step"]) if points else {}
        row["train_steps"], row["train_wall_min"] = last.get("step"), last.get("train_wall_min")
    for split in ("val", "test"):
        for mode in MODES:
            path = folder / f"{split}_{lever}_{mode}.json"
            rows = by_solver(load_rows(path), path)
            if "regress" in rows:  # a regressor's one prediction has no ODE: it fills the deterministic (Euler) column
                if len(rows) > 1:
                    raise ValueError(f"{path}: a regressor's table holds rows of other solvers ({sorted(rows)})")
                rows = {"euler": rows.pop("regress")}
                row["lever"] = f"{lever} (solver regress in the Euler columns)"
            for solver, r in rows.items():
                key = f"{split}_{mode}_{solver}"
                row[key] = r["wer"]
                row[f"{split}_{mode}_floor"] = r["floor"]
                if mode == "continuation":
                    row[f"{key}_sim"] = (r.get("sim_prompt"), r.get("sim_other"))
    return row


def fmt(x, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def best_over_floor(row: dict, split: str, mode: str) -> float | None:
    """The lowest WER of ``split``/``mode`` over the solvers, divided by its floor (``None`` if either is missing)."""
    wers = [row[f"{split}_{mode}_{s}"] for s in SOLVERS if row.get(f"{split}_{mode}_{s}") is not None]
    floor = row.get(f"{split}_{mode}_floor")
    return min(wers) / floor if wers and floor else None


def training(row: dict) -> str:
    """``"2,500 steps, 84 min"`` from the learning curve's last point (``-`` where the curve has no wall time)."""
    steps, minutes = row.get("train_steps"), row.get("train_wall_min")
    if steps is None:
        return "-"
    return f"{steps:,} steps, {minutes:.0f} min" if minutes is not None else f"{steps:,} steps"


def markdown(rows: list[dict], callback_step: int) -> str:
    def floor(key: str) -> str:
        vals = {fmt(r.get(key)) for r in rows if r.get(key) is not None}
        return "/".join(sorted(vals)) or "-"

    head = ["lever", f"val/wer, step {callback_step:,} (callback)",
            f"val text-only, Euler (floor {floor('val_text-only_floor')})",
            f"val continuation, Euler (floor {floor('val_continuation_floor')})",
            f"test text-only, Euler / ancestral T = 0.5 (floor {floor('test_text-only_floor')})",
            f"test continuation, Euler / ancestral T = 0.5 (floor {floor('test_continuation_floor')})",
            "test similarity own / other, Euler; ancestral",
            "test best / floor, text-only / continuation", "training (curve's last step, wall time)"]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for r in rows:
        sims = []
        for s in SOLVERS:
            own, other = r.get(f"test_continuation_{s}_sim") or (None, None)
            sims.append(f"{fmt(own)} / {fmt(other)}")
        cells = [r["lever"], fmt(r.get("callback_wer")), fmt(r.get("val_text-only_euler")),
                 fmt(r.get("val_continuation_euler")),
                 " / ".join(fmt(r.get(f"test_text-only_{s}")) for s in SOLVERS),
                 " / ".join(fmt(r.get(f"test_continuation_{s}")) for s in SOLVERS), "; ".join(sims),
                 " / ".join(fmt(best_over_floor(r, "test", m), 2) for m in MODES), training(r)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--levers", nargs="+", required=True, help="lever names (runs/tts/ablate_<lever>)")
    p.add_argument("--folder", type=Path, default=Path("results/tts/ablation"), help="where ablate_wer wrote")
    p.add_argument("--callback-step", type=int, default=1000, help="the WER callback's step to report")
    p.add_argument("--out", type=Path, default=None, help="write {out}.csv and {out}.json")
    args = p.parse_args(argv)
    rows = [lever_row(args.folder, lever, args.callback_step) for lever in args.levers]
    print(markdown(rows, args.callback_step))
    if args.out is not None:
        csv_path, json_path = write_table(rows, args.out)  # the (own, other) similarity pairs as lists
        print(f"wrote {csv_path}, {json_path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
