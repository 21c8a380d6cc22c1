"""tools/tts_ablation_table.py: the training-lever table from ablate_wer's result tables and the learning curves."""

import json
from pathlib import Path

import pytest

from tests.tool_modules import load_tool


def _tool():
    return load_tool("tts_ablation_table")


def _row(mode, solver, wer, floor, sim=None):
    r = {"mode": mode, "solver": solver, "wer": wer, "floor": floor, "w": 2.0}
    if sim:
        r["sim_prompt"], r["sim_other"] = sim
    return r


def _lever(folder: Path, lever: str, offset: float, ancestral_continuation: bool = True) -> None:
    tables = {
        f"val_{lever}_text-only": [_row("text-only", "euler", 1.0 + offset, 0.4)],
        f"val_{lever}_continuation": [_row("continuation", "euler", 1.2 + offset, 0.6, (0.9, 0.7))],
        f"test_{lever}_text-only": [_row("text-only", "euler", 0.7 + offset, 0.2),
                                    _row("text-only", "ancestral", 0.5 + offset, 0.2)],
        f"test_{lever}_continuation": [_row("continuation", "euler", 0.9 + offset, 0.3, (0.94, 0.78))]
        + ([_row("continuation", "ancestral", 0.8 + offset, 0.3, (0.90, 0.72))] if ancestral_continuation else []),
    }
    for name, rows in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(rows))
    (folder / f"curve_{lever}.json").write_text(json.dumps([{"step": 1000, "val_wer": 1.1 + offset},
                                                            {"step": 2500, "val_wer": 1.0 + offset,
                                                             "train_wall_min": 84.4 + 10 * offset}]))


def test_table_has_one_row_per_lever_with_every_solver(tmp_path, capsys):
    tool = _tool()
    _lever(tmp_path, "reference", 0.0)
    _lever(tmp_path, "no_join", 0.1, ancestral_continuation=False)
    assert tool.main(["--levers", "reference", "no_join", "--folder", str(tmp_path), "--out",
                      str(tmp_path / "table")]) == 0
    md = capsys.readouterr().out.splitlines()
    assert "(floor 0.200)" in md[0] and "(floor 0.300)" in md[0]
    # best / floor: text-only 0.5 / 0.2, continuation 0.8 / 0.3 (no_join: ancestral absent there, so Euler 1.0)
    assert md[2] == ("| reference | 1.100 | 1.000 | 1.200 | 0.700 / 0.500 | 0.900 / 0.800 | "
                     "0.940 / 0.780; 0.900 / 0.720 | 2.50 / 2.67 | 2,500 steps, 84 min |")
    assert md[3].startswith("| no_join | 1.200 | 1.100 | 1.300 | 0.800 / 0.600 | 1.000 / - |")
    assert md[3].endswith("| 3.00 / 3.33 | 2,500 steps, 85 min |")
    rows = json.loads((tmp_path / "table.json").read_text())
    assert [r["lever"] for r in rows] == ["reference", "no_join"]
    assert rows[0]["test_continuation_ancestral"] == pytest.approx(0.8)
    assert "test_continuation_ancestral" not in rows[1]
    assert (tmp_path / "table.csv").read_text().splitlines()[0].startswith("lever,")


def test_missing_table_and_duplicate_solver_are_refused(tmp_path):
    tool = _tool()
    with pytest.raises(FileNotFoundError, match="val_absent_text-only.json"):
        tool.main(["--levers", "absent", "--folder", str(tmp_path)])
    _lever(tmp_path, "reference", 0.0)
    path = tmp_path / "test_reference_text-only.json"
    path.write_text(json.dumps([_row("text-only", "euler", 0.7, 0.2), _row("text-only", "euler", 0.6, 0.2)]))
    with pytest.raises(ValueError, match="two rows of solver 'euler'"):
        tool.main(["--levers", "reference", "--folder", str(tmp_path)])


def test_a_regressor_fills_the_euler_columns_and_says_so(tmp_path):
    tool = _tool()
    for split, mode, wer in (("val", "text-only", 0.9), ("val", "continuation", 0.95), ("test", "text-only", 0.8),
                             ("test", "continuation", 0.85)):
        (tmp_path / f"{split}_regressor_{mode}.json").write_text(json.dumps([_row(mode, "regress", wer, 0.2)]))
    row = tool.lever_row(tmp_path, "regressor", 1000)
    assert row["lever"] == "regressor (solver regress in the Euler columns)"
    assert row["val_text-only_euler"] == 0.9 and row["test_continuation_euler"] == 0.85
    assert "test_text-only_ancestral" not in row
    (tmp_path / "val_regressor_text-only.json").write_text(json.dumps([_row("text-only", "regress", 0.9, 0.2),
                                                                      _row("text-only", "euler", 0.7, 0.2)]))
    with pytest.raises(ValueError, match="regressor's table holds rows of other solvers"):
        tool.lever_row(tmp_path, "regressor", 1000)
