"""tools/quality_nfe.py: each method's best w per NFE, chosen on the selection rows and reported from the others,
against answers picked by hand from small tables."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))

import quality_nfe  # noqa: E402


def _row(ckpt, solver, nfe, w, value, guide=None, temp=None, **kw):
    return {"checkpoint": ckpt, "solver": solver, "nfe": nfe, "guidance": w, "fid": value, "guide": guide,
            "temperature": temp, **kw}


ROWS = [
    _row("runs/a/checkpoints/s.ckpt", "midpoint", 10, 1.0, 30.0), _row("runs/a/checkpoints/s.ckpt", "midpoint", 10, 2.0, 20.0),
    _row("runs/a/checkpoints/s.ckpt", "midpoint", 20, 1.0, 25.0), _row("runs/a/checkpoints/s.ckpt", "midpoint", 20, 2.0, 26.0),
    _row("runs/a/checkpoints/s.ckpt", "midpoint", 10, 3.0, 18.0, guide="abcdef1234"),
    _row("runs/a/checkpoints/s.ckpt", "midpoint", 10, 1.5, 19.0, guide="abcdef1234"),
    _row("runs/m/checkpoints/s.ckpt", "meanflow", 1, 1.0, 40.0), _row("runs/m/checkpoints/s.ckpt", "meanflow", 1, 1.5, 35.0),
]


def test_best_w_per_method_and_nfe():
    best = quality_nfe.best_per_nfe(ROWS, ROWS, "fid", minimize=True)
    got = {(b["key"][1], b["key"][3], b["nfe"]): (b["w"], b["row"]["fid"]) for b in best}
    assert got == {("midpoint", None, 10): (2.0, 20.0), ("midpoint", None, 20): (1.0, 25.0),
                   ("midpoint", "abcdef1234", 10): (3.0, 18.0), ("meanflow", None, 1): (1.5, 35.0)}


def test_chosen_on_validation_reported_on_test():
    val = [_row("c", "ancestral", 5, 1.0, 0.3), _row("c", "ancestral", 5, 2.0, 0.5)]
    test = [_row("c", "ancestral", 5, 1.0, 0.9), _row("c", "ancestral", 5, 2.0, 0.4)]
    (b,) = quality_nfe.best_per_nfe(val, test, "fid", minimize=False)
    assert b["w"] == 2.0 and b["row"]["fid"] == 0.4 and b["selected_on"] == 0.5  # not test's best (0.9 at w 1)
    with pytest.raises(ValueError, match="no row of .* at NFE 5, w 2.0"):
        quality_nfe.best_per_nfe(val, test[:1], "fid", minimize=False)


def test_planning_rows_use_nfe_per_plan_and_the_cli_writes_table_and_figure(tmp_path, capsys):
    rows = [{"checkpoint": "runs/p/checkpoints/x.ckpt", "solver": "ddpm", "nfe_per_plan": 100.0, "guidance": 1.5,
             "normalized_return_mean": 0.7, "normalized_return_se": 0.01, "ms_per_plan": 1200.0}]
    f = tmp_path / "rows.json"
    f.write_text(json.dumps(rows))
    out = tmp_path / "best"
    assert quality_nfe.main(["--rows", str(f), "--metric", "normalized_return_mean", "--maximize", "--name",
                             "runs/p=DDPM-v", "--out", str(out)]) == 0
    table = json.loads((tmp_path / "best.json").read_text())
    assert table[0]["method"] == "DDPM-v, ddpm, CFG" and table[0]["nfe"] == 100.0
    assert table[0]["normalized_return_se"] == 0.01 and (tmp_path / "best.png").is_file()
    assert "| DDPM-v, ddpm, CFG | 100 | 1.5 | 0.7 ± 0.01 |" in capsys.readouterr().out
