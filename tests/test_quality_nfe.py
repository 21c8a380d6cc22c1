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
    got = {(dict(b["key"][1])["solver"], dict(b["key"][1])["guide"], b["nfe"]): (b["w"], b["row"]["fid"]) for b in best}
    assert got == {("midpoint", None, 10): (2.0, 20.0), ("midpoint", None, 20): (1.0, 25.0),
                   ("midpoint", "abcdef1234", 10): (3.0, 18.0), ("meanflow", None, 1): (1.5, 35.0)}


def test_chosen_on_validation_reported_on_test():
    val = [_row("c", "ancestral", 5, 1.0, 0.3), _row("c", "ancestral", 5, 2.0, 0.5)]
    test = [_row("c", "ancestral", 5, 1.0, 0.9), _row("c", "ancestral", 5, 2.0, 0.4)]
    (b,) = quality_nfe.best_per_nfe(val, test, "fid", minimize=False)
    assert b["w"] == 2.0 and b["row"]["fid"] == 0.4 and b["selected_on"] == 0.5  # not test's best (0.9 at w 1)
    with pytest.raises(ValueError, match="no row of .* at NFE 5, w 2.0"):
        quality_nfe.best_per_nfe(val, test[:1], "fid", minimize=False)
    # TTS: the validation rows say split val (and a 1 s prompt), the test rows split test (3 s): one method
    val = [_row("c", "ancestral", 16, w, v, mode="continuation", split="val", prompt_seconds=1.0, seed=0)
           for w, v in ((1.0, 0.9), (2.0, 0.5))]
    test = [_row("c", "ancestral", 16, 2.0, 0.6, mode="continuation", split="test", prompt_seconds=3.0, seed=0)]
    (b,) = quality_nfe.best_per_nfe(val, test, "fid", minimize=True)
    assert b["w"] == 2.0 and b["row"]["fid"] == 0.6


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


def test_ties_go_to_the_lower_weight_by_value_and_duplicates_are_refused():
    rows = [_row("c", "euler", 4, 10.0, 5.0), _row("c", "euler", 4, 2.0, 5.0)]
    (b,) = quality_nfe.best_per_nfe(rows, rows, "fid", minimize=True)
    assert b["w"] == 2.0  # as numbers: 2 < 10 (as strings "10.0" < "2.0")
    twice = [_row("c", "euler", 4, 2.0, 5.0, seed=0), _row("c", "euler", 4, 2.0, 6.0, seed=1)]
    with pytest.raises(ValueError, match="two rows of c at NFE 4, w 2.0.*seeds 0 and 1"):
        quality_nfe.best_per_nfe(twice, twice, "fid", minimize=True)


def test_other_task_settings_are_other_methods():
    rows = [_row("c", "euler", 4, 2.0, 20.0, num_samples=1000), _row("c", "euler", 4, 2.0, 25.0, num_samples=2000),
            _row("c", "euler", 4, 1.0, 21.0, num_samples=1000)]
    best = quality_nfe.best_per_nfe(rows, rows, "fid", minimize=True)
    assert sorted((b["row"]["num_samples"], b["w"], b["row"]["fid"]) for b in best) == [(1000, 2.0, 20.0),
                                                                                        (2000, 2.0, 25.0)]


def test_labels_name_guides_by_their_checkpoint_the_longest_pattern_winning():
    row = _row("runs/mnist_fmot/checkpoints/e-step=2000.ckpt", "midpoint", 10, 2.0, 1.0, guide="ab" * 32,
               guide_checkpoint="runs/mnist_fmot/checkpoints/e-step=500.ckpt")
    key = quality_nfe.method_key(row)
    names = [("mnist_fmot/", "FM-OT"), ("step=500", "step-500")]
    assert quality_nfe.label_of(key, names, row) == "FM-OT, midpoint, auto (step-500)"
