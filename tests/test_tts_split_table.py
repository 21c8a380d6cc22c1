"""tools/tts_split_table.py: the error split's lines from the split and continuation tables, joined by setting,
filtered by weights, against numbers written by hand."""

import json
from pathlib import Path

import pytest

from tests.tool_modules import load_tool


def _tool():
    return load_tool("tts_split_table")


def _row(mode, durations, solver, w, wer, floor, weights="A", **extra):
    r = {"mode": mode, "durations": durations, "solver": solver, "guidance": w, "wer": wer, "floor": floor,
         "n": 40, "weights_sha256": weights, "temperature": 0.5 if solver == "ancestral" else None}
    r.update(extra)
    return r


def _write(folder: Path, name: str, rows) -> None:
    (folder / f"{name}.json").write_text(json.dumps(rows))


def test_lines_join_val_and_test_by_setting_and_keep_only_the_named_weights(tmp_path):
    tool = _tool()
    _write(tmp_path, "val_flow_text-only", [_row("text-only", "predicted", "euler", 2.0, 0.60, 0.25),
                                            _row("text-only", "reference", "euler", 2.0, 0.40, 0.25),
                                            _row("text-only", "predicted", "euler", 2.0, 0.99, 0.25, weights="OLD")])
    _write(tmp_path, "test_flow_text-only", [_row("text-only", "reference", "euler", 2.0, 0.30, 0.20)])
    _write(tmp_path, "test_flow_continuation", [
        _row("continuation", "predicted", "ancestral", 2.0, 0.66, 0.30, wer_first=0.9, floor_first=0.3,
             wer_rest=0.5, floor_rest=0.3, boundary_jump=2.5, floor_boundary_jump=1.2)])
    _write(tmp_path, "val_regressor_text-only", [_row("text-only", "predicted", "regress", 1.0, 0.8, 0.25, weights="R")])
    lines = tool.split_lines(tmp_path, {"flow": "A", "regressor": "R"})
    by = {(x["mode"], x["model"], x["durations"], x["sampler"]): x for x in lines}
    assert len(lines) == 4  # the OLD weights' row is left out
    ref = by[("text-only", "flow", "reference", "euler, w 2")]
    assert (ref["val_wer"], ref["test_wer"], ref["test_floor"]) == (0.40, 0.30, 0.20)
    assert ref["test_over_floor"] == pytest.approx(1.5)
    pred = by[("text-only", "flow", "predicted", "euler, w 2")]
    assert pred["val_wer"] == 0.60 and pred["test_wer"] is None and pred["test_over_floor"] is None
    cont = by[("continuation", "flow", "predicted", "ancestral T 0.5, w 2")]
    assert (cont["wer_first"], cont["wer_rest"], cont["boundary_jump"]) == (0.9, 0.5, 2.5)
    assert cont["test_over_floor"] == pytest.approx(2.2)
    assert by[("text-only", "regressor", "predicted", "regress, w 1")]["val_wer"] == 0.8


def test_two_rows_of_one_setting_are_refused_and_the_prompt_table_orders_same_first(tmp_path):
    tool = _tool()
    _write(tmp_path, "val_flow_text-only", [_row("text-only", "predicted", "euler", 2.0, 0.6, 0.25),
                                            _row("text-only", "predicted", "euler", 2.0, 0.7, 0.25)])
    with pytest.raises(ValueError, match="two rows of the setting"):
        tool.split_lines(tmp_path, {"flow": None})
    _write(tmp_path, "test_prompt_source", [
        _row("continuation", "predicted", "ancestral", 2.0, 0.8, 0.25, prompt_source="other", sim_prompt=0.9),
        _row("continuation", "predicted", "ancestral", 2.0, 0.6, 0.30, prompt_source="same", sim_prompt=0.95)])
    prompt = tool.prompt_lines(tmp_path, "A")
    assert [p["prompt_source"] for p in prompt] == ["same", "other"]
    assert prompt[1]["test_over_floor"] == pytest.approx(3.2)
    md = tool.markdown([], prompt)
    assert md[5].startswith("| same | ancestral T 0.5, w 2 | 0.600 (0.300) | 2.00 |")


def test_main_writes_the_tables_and_refuses_an_empty_folder(tmp_path):
    tool = _tool()
    with pytest.raises(SystemExit, match="no rows under"):
        tool.main(["--root", str(tmp_path), "--out", str(tmp_path / "t")])
    _write(tmp_path, "val_flow_text-only", [_row("text-only", "predicted", "euler", 2.0, 0.6, 0.25)])
    md = tool.main(["--root", str(tmp_path), "--out", str(tmp_path / "t")])
    assert md[2] == "| text-only | flow | predicted | euler, w 2 | 0.600 (0.250) | - | - | - | - | - |"
    assert json.loads((tmp_path / "t.json").read_text())[0]["val_wer"] == 0.6
    assert (tmp_path / "t.md").read_text().startswith("| mode | model |")


def test_the_own_prompt_row_comes_from_the_split_when_the_prompt_table_has_only_other(tmp_path):
    tool = _tool()
    _write(tmp_path, "test_prompt_source", [
        _row("continuation", "predicted", "ancestral", 2.0, 0.8, 0.25, prompt_source="other")])
    _write(tmp_path, "test_flow_continuation", [
        _row("continuation", "predicted", "ancestral", 2.0, 0.6, 0.30),
        _row("continuation", "reference", "ancestral", 2.0, 0.7, 0.30),
        _row("continuation", "predicted", "euler", 2.0, 0.9, 0.30)])
    prompt = tool.prompt_lines(tmp_path, "A")
    assert [(p["prompt_source"], p["test_wer"]) for p in prompt] == [("same", 0.6), ("other", 0.8)]
