"""Two real processes adding rows to one result table at once keep every row (issue 34, item 6).

The table is :class:`gf.evaluation.table.ResultTable`. To run the same test against another implementation (e.g.
the table before its file lock, ``git show ad28025:gf/evaluation/table.py > /tmp/old_table.py``), point
``GF_RACE_TABLE`` at that file: ``GF_RACE_TABLE=/tmp/old_table.py pytest tests/test_table_race.py``.
"""

from __future__ import annotations

import importlib.util
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import pytest

#: per process: RUNS evaluations (a ResultTable each, as a sweep of `gf evaluate` calls sharing one --out) of
#: ROWS_PER_RUN rows. A table re-writes its own rows with every write, so rows are lost for good where a run's last
#: write meets the other process's: many short runs give the race many chances.
RUNS, ROWS_PER_RUN = 30, 4
ROWS = RUNS * ROWS_PER_RUN


def _table_class(impl: str | None):
    if not impl:
        from gf.evaluation.table import ResultTable

        return ResultTable
    spec = importlib.util.spec_from_file_location("race_table_impl", impl)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ResultTable


def _writer(impl: str | None, out: str, tag: str, runs: int, rows: int, keyless: int, barrier) -> None:
    cls = _table_class(impl)
    barrier.wait()
    for run in range(runs):
        table = cls(out)
        for i in range(rows):
            table.add({"writer": tag, "run": run, "i": i, "value": i * 0.5}, key=f"{tag}-{run}-{i}")
    for i in range(keyless):  # rows without a cell key (e.g. rows written before keys existed) are kept too
        table.add({"writer": tag, "keyless": i})


def _race(out: Path, runs: int, rows: int, keyless: int = 0) -> list[dict]:
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    impl = os.environ.get("GF_RACE_TABLE")
    procs = [ctx.Process(target=_writer, args=(impl, str(out), tag, runs, rows, keyless, barrier))
             for tag in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=300)
        assert p.exitcode == 0, f"writer exited with {p.exitcode}"
    return json.loads(out.with_name(out.name + ".json").read_text())


def test_two_processes_writing_one_table_keep_every_row(tmp_path):
    out = tmp_path / "table"
    rows = _race(out, RUNS, ROWS_PER_RUN)
    keys = [r.get("cell_key") for r in rows]
    expected = {f"{tag}-{run}-{i}" for tag in "ab" for run in range(RUNS) for i in range(ROWS_PER_RUN)}
    lost = expected - set(keys)
    assert not lost, f"{len(lost)} of {2 * ROWS} rows lost: {sorted(lost)[:10]}"
    assert len(keys) == len(set(keys)) == 2 * ROWS  # one row per cell
    csv_lines = out.with_name("table.csv").read_text().splitlines()
    assert len(csv_lines) == 2 * ROWS + 1  # the CSV holds the same rows
    assert not any(p.name.endswith(".tmp") or p.name.endswith(".lock") for p in tmp_path.iterdir())


def test_two_processes_keep_rows_without_keys(tmp_path):
    out = tmp_path / "table"
    rows = _race(out, 1, 10, keyless=15)
    keyless = {(r["writer"], r["keyless"]) for r in rows if "keyless" in r}
    assert keyless == {(tag, i) for tag in "ab" for i in range(15)}
    assert len([r for r in rows if "keyless" in r]) == 30 and len([r for r in rows if r.get("cell_key")]) == 20


def test_a_row_another_process_recomputed_replaces_the_earlier_one(tmp_path):
    """One process after another (no race): a key of the earlier file that another process recomputed is written
    once, as its newer row; a key both computed is written once."""
    if os.environ.get("GF_RACE_TABLE"):
        pytest.skip("cannot run against the old table (GF_RACE_TABLE): it checks the lock, which that table lacks")
    from gf.evaluation.table import ResultTable

    ResultTable(tmp_path / "t").add({"v": 0}, key="earlier")
    first = ResultTable(tmp_path / "t")
    first.add({"v": 1}, key="both")
    second = ResultTable(tmp_path / "t")
    second.add({"v": 2}, key="earlier")  # recomputed by another process
    second.add({"v": 3}, key="both")
    first.add({"v": 4}, key="later")
    rows = json.loads((tmp_path / "t.json").read_text())
    assert sorted(r["cell_key"] for r in rows) == ["both", "earlier", "later"]
    assert {r["cell_key"]: r["v"] for r in rows}["earlier"] == 2
    # a table that drops the rows of the file at its start (keep_previous=False) keeps the rows others add later
    other = ResultTable(tmp_path / "u")
    other.add({"v": 0}, key="before")
    fresh = ResultTable(tmp_path / "u", keep_previous=False)
    other.add({"v": 5}, key="after")
    fresh.add({"v": 6}, key="fresh")
    rows = json.loads((tmp_path / "u.json").read_text())
    assert sorted(r["cell_key"] for r in rows) == ["after", "fresh"]


def test_the_lock_is_exclusive_and_its_file_goes(tmp_path):
    if os.environ.get("GF_RACE_TABLE"):
        pytest.skip("cannot run against the old table (GF_RACE_TABLE): it checks the lock, which that table lacks")
    from gf.evaluation.table import file_lock

    ctx = mp.get_context("spawn")
    path = tmp_path / "x.lock"
    with file_lock(path):
        assert path.exists()
        p = ctx.Process(target=_try_lock, args=(str(path), str(tmp_path / "got")))
        p.start()
        deadline = time.monotonic() + 120
        while not (tmp_path / "got.started").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        p.join(timeout=1.0)
        assert (tmp_path / "got.started").exists()
        assert p.is_alive() and not (tmp_path / "got").exists()  # the other process waits for the lock
    p.join(timeout=120)
    assert p.exitcode == 0 and (tmp_path / "got").exists()
    assert not path.exists()


def _try_lock(path: str, marker: str) -> None:
    from gf.evaluation.table import file_lock

    Path(marker + ".started").write_text("")
    with file_lock(path):
        Path(marker).write_text("locked")
