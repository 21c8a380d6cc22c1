"""tools/tts_curve.py: the TTS learning curve from a run's TensorBoard events (and gf evaluate tables)."""

import json
from pathlib import Path

import pytest

from tests.tool_modules import load_tool

pytest.importorskip("tensorboard")
from torch.utils.tensorboard import SummaryWriter  # noqa: E402


def _tool():
    return load_tool("tts_curve")


def _events(folder: Path, scalars: dict) -> None:
    w = SummaryWriter(str(folder))
    for tag, points in scalars.items():
        for step, value in points:
            w.add_scalar(tag, value, step)
    w.close()


def test_curve_merges_versions_and_eval_rows(tmp_path):
    run = tmp_path / "run"
    _events(run / "logs" / "version_0", {"val/wer": [(1000, 1.2)], "val/wer_floor": [(1000, 0.27)],
                                          "val/loss": [(500, 0.6), (1000, 0.55)], "train/loss": [(990, 0.44)]})
    _events(run / "logs" / "version_1", {"val/wer": [(2000, 1.05)], "val/loss": [(2000, 0.42)]})  # a resumed fit
    rows = tmp_path / "steps.json"
    rows.write_text(json.dumps([{"step": 1500, "wer": 0.9, "floor": 0.35, "n": 40, "split": "val", "solver": "euler",
                                 "nfe": 16, "w": 2.0}]))
    out = tmp_path / "curve"
    _tool().main(["--run", str(run), "--out", str(out), "--eval-rows", str(rows)])
    got = json.loads(out.with_suffix(".json").read_text())
    assert [(r["source"], r["step"], round(r["val_wer"], 5)) for r in got] == [
        ("WERCallback", 1000, 1.2), ("WERCallback", 2000, 1.05),
        ("gf evaluate (40 val utterances, euler NFE 16, w = 2.0)", 1500, 0.9)]
    assert got[0]["val_wer_floor"] == pytest.approx(0.27) and got[1]["val_loss"] == pytest.approx(0.42)
    assert got[2]["val_wer_floor"] == 0.35
    assert out.with_suffix(".png").is_file()


def test_curve_errors_name_the_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="no version_"):
        _tool().main(["--run", str(tmp_path), "--out", str(tmp_path / "c")])
    _events(tmp_path / "logs" / "version_0", {"train/loss": [(1, 1.0)]})
    with pytest.raises(SystemExit, match="no val/wer"):
        _tool().main(["--run", str(tmp_path), "--out", str(tmp_path / "c")])
