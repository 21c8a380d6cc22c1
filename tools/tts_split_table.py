"""The TTS error split (docs/tts.md "Where the error comes from"), from the tables ``bash tools/tts_results.sh split``
and ``continuation`` write under ``results/tts/split/``.

One line per model (the flow, the regressor), durations (predicted by the duration model, or the utterance's own
reference durations), sampler and guidance weight, with the validation and the test WER, each against its floor
(the ground truth through the vocoder and the judge), and the test WER over its floor. Continuation lines also
carry the test WER on the first words after the prompt and on the rest (with their floors) and the prompt-end level
jump (1.0: none beyond the usual frame-to-frame change). A second table compares the utterance's own prompt with
another utterance's of the same speaker (``test_prompt_source.json``). The shares read off the first table:

* the duration model's: WER(predicted) - WER(reference), same model and sampler;
* the conditioning's: the regressor's WER, which has no sampling error, against the flow's at the same durations.

Only the rows of ``--flow`` / ``--regressor``'s weights are read (a table may hold rows of an earlier run at the same
path). Writes ``{out}.csv`` / ``{out}.json`` (both tables' rows, ``table`` naming which) and prints Markdown.

    python tools/tts_split_table.py --flow runs/tts/espeak_cpu --regressor runs/tts/ablate_regressor \\
        --out results/tts/split/table
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gf.evaluation.table import write_table  # noqa: E402

MODES = ("text-only", "continuation")
SPLITS = ("val", "test")


def load(path: Path, weights: str | None) -> list[dict]:
    """The rows of ``path`` (``[]`` when it does not exist), only those of ``weights`` when given."""
    if not path.is_file():
        return []
    rows = json.loads(path.read_text())
    if not isinstance(rows, list):
        raise ValueError(f"{path}: expected a JSON list of rows")
    return [r for r in rows if weights is None or r.get("weights_sha256") == weights]


def setting(row: dict) -> tuple:
    """What tells two lines apart: durations, solver, temperature (stochastic solvers only), guidance."""
    from gf.sampling import reads, sampler_names

    solver = row.get("solver")
    temp = row.get("temperature") if solver in sampler_names() and "temperature" in reads(solver) else None
    return (row.get("durations") or "predicted", row.get("solver"), temp, row.get("guidance"))


def sampler_label(key: tuple) -> str:
    _, solver, temp, w = key
    return f"{solver}{'' if temp is None else f' T {temp:g}'}, w {w:g}"


def _index(rows: list[dict], path: Path) -> dict[tuple, dict]:
    out: dict[tuple, dict] = {}
    for r in rows:
        k = setting(r)
        if k in out:
            raise ValueError(f"{path}: two rows of the setting {k} for one checkpoint's weights")
        out[k] = r
    return out


def _num(v: Any) -> float | None:
    return None if v is None else float(v)


def split_lines(root: Path, models: dict[str, str | None]) -> list[dict]:
    """One dict per (mode, model, setting) with its validation and test numbers."""
    lines: list[dict] = []
    for mode in MODES:
        for model, weights in models.items():
            tables = {s: _index(load(root / f"{s}_{model}_{mode}.json", weights), root / f"{s}_{model}_{mode}.json")
                      for s in SPLITS}
            keys = sorted(set(tables["val"]) | set(tables["test"]), key=lambda k: tuple(map(str, k)))
            for k in keys:
                line: dict[str, Any] = {"table": "split", "mode": mode, "model": model, "durations": k[0],
                                        "sampler": sampler_label(k)}
                for s in SPLITS:
                    r = tables[s].get(k)
                    line[f"{s}_wer"] = _num(r.get("wer")) if r else None
                    line[f"{s}_floor"] = _num(r.get("floor")) if r else None
                    line[f"{s}_n"] = r.get("n") if r else None
                t = tables["test"].get(k) or {}
                w, f = line["test_wer"], line["test_floor"]
                line["test_over_floor"] = w / f if w is not None and f else None
                for field in ("wer_first", "floor_first", "wer_rest", "floor_rest", "boundary_jump",
                              "floor_boundary_jump", "sim_prompt", "rtf"):
                    line[field] = _num(t.get(field))
                lines.append(line)
    return lines


def prompt_rows(root: Path, weights: str | None) -> list[dict]:
    """The rows of ``test_prompt_source.json``, and for each of its settings without an own-prompt (``same``) row
    there, the row of the same setting with predicted durations from ``test_flow_continuation.json`` (the split's
    own-prompt continuation: the same evaluation, so ``continuation`` need not run it twice)."""
    rows = load(root / "test_prompt_source.json", weights)
    have = {setting(r) for r in rows if (r.get("prompt_source") or "same") == "same"}
    want = {setting(r) for r in rows} - have
    split = [r for r in load(root / "test_flow_continuation.json", weights)
             if (r.get("durations") or "predicted") == "predicted" and (r.get("prompt_source") or "same") == "same"]
    return rows + [r for r in split if setting(r) in want]


def prompt_lines(root: Path, weights: str | None) -> list[dict]:
    out = []
    for r in prompt_rows(root, weights):
        line = {"table": "prompt_source", "mode": "continuation", "model": "flow",
                "prompt_source": r.get("prompt_source") or "same", "sampler": sampler_label(setting(r)),
                "test_wer": _num(r.get("wer")), "test_floor": _num(r.get("floor")), "test_n": r.get("n")}
        line["test_over_floor"] = line["test_wer"] / line["test_floor"] if line["test_floor"] else None
        for field in ("wer_first", "floor_first", "wer_rest", "floor_rest", "boundary_jump", "floor_boundary_jump",
                      "sim_prompt", "sim_other"):
            line[field] = _num(r.get(field))
        out.append(line)
    return sorted(out, key=lambda x: (x["prompt_source"] != "same", x["sampler"]))


def _f(v: Any, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _pair(a: Any, b: Any) -> str:
    return "-" if a is None else f"{a:.3f} ({_f(b)})"


def markdown(split: list[dict], prompt: list[dict]) -> list[str]:
    md = ["| mode | model | durations | sampler | val WER (floor) | test WER (floor) | test / floor | "
          "test first words (floor) | test rest (floor) | prompt-end jump (GT) |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for x in split:
        md.append(f"| {x['mode']} | {x['model']} | {x['durations']} | {x['sampler']} | "
                  f"{_pair(x['val_wer'], x['val_floor'])} | {_pair(x['test_wer'], x['test_floor'])} | "
                  f"{_f(x['test_over_floor'], 2)} | {_pair(x['wer_first'], x['floor_first'])} | "
                  f"{_pair(x['wer_rest'], x['floor_rest'])} | {_pair(x['boundary_jump'], x['floor_boundary_jump'])} |")
    if prompt:
        md += ["", "| prompt | sampler | test WER (floor) | test / floor | first words (floor) | rest (floor) | "
                   "prompt-end jump (GT) | similarity own / other |",
               "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for x in prompt:
            md.append(f"| {x['prompt_source']} | {x['sampler']} | {_pair(x['test_wer'], x['test_floor'])} | "
                      f"{_f(x['test_over_floor'], 2)} | {_pair(x['wer_first'], x['floor_first'])} | "
                      f"{_pair(x['wer_rest'], x['floor_rest'])} | "
                      f"{_pair(x['boundary_jump'], x['floor_boundary_jump'])} | "
                      f"{_f(x['sim_prompt'])} / {_f(x['sim_other'])} |")
    return md


def main(argv=None) -> list[str]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--root", default="results/tts/split", help="the folder of the split's tables")
    p.add_argument("--flow", default=None, help="the flow's checkpoint or run: only its rows (default: all rows)")
    p.add_argument("--regressor", default=None, help="the regressor's checkpoint or run: only its rows")
    p.add_argument("--out", required=True, help="output prefix")
    a = p.parse_args(argv)
    from gf.evaluation.selection import weights_of

    root = Path(a.root)
    models = {"flow": weights_of(a.flow) if a.flow else None,
              "regressor": weights_of(a.regressor) if a.regressor else None}
    split = split_lines(root, models)
    if not split:
        raise SystemExit(f"tts_split_table: no rows under {root} (run: bash tools/tts_results.sh split)")
    prompt = prompt_lines(root, models["flow"])
    write_table(split + prompt, a.out)
    md = markdown(split, prompt)
    Path(a.out + ".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return md


if __name__ == "__main__":
    main()
