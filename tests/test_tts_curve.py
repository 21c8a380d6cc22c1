"""tools/tts_curve.py: the TTS learning curve from a run's TensorBoard events (and gf evaluate tables)."""

import json
from pathlib import Path

import pytest

from tests.tool_modules import load_tool

pytest.importorskip("tensorboard")
from torch.utils.tensorboard import SummaryWriter  # noqa: E402


def _tool():
    return load_tool("tts_curve")


def _events(folder: Path, scalars: dict, walls: dict | None = None) -> None:
    w = SummaryWriter(str(folder))
    for tag, points in scalars.items():
        for step, value in points:
            w.add_scalar(tag, value, step, walltime=(walls or {}).get((tag, step)))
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


def test_train_minutes_add_up_over_versions_without_the_gap(tmp_path):
    run = tmp_path / "run"
    t0 = 1_800_000_000.0
    _events(run / "logs" / "version_0", {"val/wer": [(100, 1.3)], "train/loss": [(50, 1.0), (100, 0.9)]},
            {("train/loss", 50): t0, ("train/loss", 100): t0 + 600})
    # resumed an hour later: 300 s more for steps 100 -> 200
    _events(run / "logs" / "version_1", {"val/wer": [(200, 1.1)], "train/loss": [(150, 0.8), (200, 0.7)]},
            {("train/loss", 150): t0 + 4200, ("train/loss", 200): t0 + 4500})
    tool = _tool()
    wall = tool.train_wall_minutes(run)
    assert [s for s, _ in wall] == [50, 100, 150, 200]
    assert [round(m, 6) for _, m in wall] == [0.0, 10.0, 10.0, 15.0]
    assert tool.wall_at(wall, 120) == pytest.approx(10.0) and tool.wall_at(wall, 10) is None
    out = tmp_path / "curve"
    tool.main(["--run", str(run), "--out", str(out)])
    got = json.loads(out.with_suffix(".json").read_text())
    assert [(r["step"], r["train_wall_min"]) for r in got] == [(100, pytest.approx(10.0)), (200, pytest.approx(15.0))]
