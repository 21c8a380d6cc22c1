"""tools/rl_planner_table.py onestep: the one-step planner's best w at each jump count (chosen on validation, read
from the test rows) beside the other planners' chosen cells and the baseline at K = 100, against answers picked by
hand from small tables."""

import json

import pytest

from tests.tool_modules import load_tool


def _row(solver, steps, w, ret, temperature=None, nfe=None, ms=10.0, sha="a"):
    row = {"solver": solver, "steps": steps, "guidance": w, "seed": 0, "precision": "32", "noise_std": 1.0,
           "normalized_return_mean": ret, "normalized_return_se": 0.01, "mean_length": 100.0 * ret,
           "nfe_per_plan": float(nfe if nfe is not None else steps), "ms_per_plan": ms, "weights_sha256": sha}
    return row if temperature is None else {**row, "temperature": temperature}


def _write(root, kind, name, rows):
    (root / kind).mkdir(parents=True, exist_ok=True)
    (root / kind / f"{name}_s0.json").write_text(json.dumps(rows))


def test_onestep_table_best_w_per_jump_count(tmp_path):
    tool = load_tool("rl_planner_table")
    # meanflow: 1 jump is best at w 2 (0.30), 2 jumps at w 1 (0.40); the test rows are what the table reports
    _write(tmp_path, "val", "meanflow", [_row("meanflow", 1, 1.0, 0.20), _row("meanflow", 1, 2.0, 0.30, ms=3),
                                         _row("meanflow", 2, 1.0, 0.40), _row("meanflow", 2, 2.0, 0.35)])
    _write(tmp_path, "test", "meanflow", [_row("meanflow", 1, 2.0, 0.33, ms=3), _row("meanflow", 2, 1.0, 0.44)])
    _write(tmp_path, "val", "v_ot", [_row("ancestral", 5, 2.0, 0.5, 0.25), _row("ancestral", 10, 1.0, 0.6, 0.25)])
    _write(tmp_path, "test", "v_ot", [_row("ancestral", 10, 1.0, 0.55, 0.25)])
    _write(tmp_path, "val", "ddpm_v", [_row("ddpm", 10, 1.5, 0.7, 0.25), _row("ddpm", 10, 1.0, 0.6, 0.25)])
    _write(tmp_path, "test", "ddpm_v", [_row("ddpm", 10, 1.5, 0.65, 0.25),
                                        _row("ddpm", 100, 1.5, 0.75, 0.25, ms=900.0)])
    tool.main(["onestep", "--root", str(tmp_path), "--methods", "v_ot", "--seed", "0"])
    out = json.loads((tmp_path / "onestep_s0.json").read_text())["rows"]
    got = [(r["method"], r["setting"]["steps"], r["setting"]["guidance"], r["normalized_return_mean"]) for r in out]
    assert got == [("meanflow", 1, 2.0, 0.33), ("meanflow", 2, 1.0, 0.44), ("v_ot", 10, 1.0, 0.55),
                   ("ddpm_v", 10, 1.5, 0.65), ("ddpm_v", 100, 1.5, 0.75)]
    assert out[0]["ms_per_plan"] == 3 and out[-1]["ms_per_plan"] == 900.0
    assert out[0]["val"] == pytest.approx(0.30)
    md = (tmp_path / "onestep_s0.md").read_text()
    assert "| MeanFlow, 1 jump |" in md and "| MeanFlow, 2 jumps |" in md and "K = 100" in md


def test_onestep_table_names_the_missing_validation_rows(tmp_path):
    tool = load_tool("rl_planner_table")
    with pytest.raises(FileNotFoundError, match="meanflow_s0.json: no val rows of meanflow"):
        tool.main(["onestep", "--root", str(tmp_path), "--seed", "0"])
