"""``--resume`` reuses only rows of the same code (issue 34, item 6): ``code_sha`` in every row, and rows of other
code recomputed (or kept, marked, with ``--reuse-other-code``)."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from gf.evaluation.provenance import CODE_PACKAGES, code_sha, provenance, source_digest
from gf.evaluation.table import ResultTable


def _tree(root, files):
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_code_hash_follows_the_source_of_gf_tasks_and_datamodules(tmp_path):
    assert set(CODE_PACKAGES) == {"gf", "tasks", "datamodules"}
    _tree(tmp_path, {"gf/a.py": "x = 1\n", "gf/sub/b.py": "y = 2\n", "tasks/t.py": "", "datamodules/d.py": ""})
    base = source_digest(tmp_path)
    assert re.fullmatch(r"[0-9a-f]{16}", base) and source_digest(tmp_path) == base
    _tree(tmp_path, {"gf/README.md": "docs", "gf/__pycache__/a.cpython-311.py": "junk", "tools/x.py": "z = 3\n"})
    assert source_digest(tmp_path) == base  # not source of the packages
    for name, text in {"gf/sub/b.py": "y = 3\n", "tasks/t.py": "#\n", "datamodules/d.py": "#\n"}.items():
        old = (tmp_path / name).read_text()
        _tree(tmp_path, {name: text})
        assert source_digest(tmp_path) != base, name
        _tree(tmp_path, {name: old})
    assert source_digest(tmp_path) == base
    (tmp_path / "gf/sub/b.py").rename(tmp_path / "gf/sub/c.py")  # a moved file is other code
    assert source_digest(tmp_path) != base


def test_the_installed_code_hash_is_recorded_in_every_row():
    from gf.module import GuidedFlowModule
    from gf.nets import MLPVelocityNet

    sha = code_sha()
    assert re.fullmatch(r"[0-9a-f]{16}", sha) and code_sha() == sha
    import gf

    assert source_digest(Path(gf.__file__).resolve().parents[1]) == sha
    module = GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1))
    assert provenance(module, None)["code_sha"] == sha


def _file_with_rows(tmp_path, rows):
    (tmp_path / "t.json").write_text(json.dumps(rows))
    return tmp_path / "t"


def test_resume_recomputes_rows_of_other_code_and_says_so_once(tmp_path, capsys):
    sha = code_sha()
    out = _file_with_rows(tmp_path, [
        {"cell_key": "same", "value": 1, "code_sha": sha},
        {"cell_key": "other1", "value": 2, "code_sha": "0" * 16},
        {"cell_key": "other2", "value": 3, "code_sha": "0" * 16},
        {"cell_key": "old", "value": 4},  # written before rows had a code hash
    ])
    table = ResultTable(out, resume=True)
    err = capsys.readouterr().err
    assert err.count("came from other code") == 1
    assert f"3 rows of {tmp_path / 't.json'} came from other code" in err
    assert "recomputing; --reuse-other-code keeps them" in err and sha in err and "0" * 16 in err
    assert table.lookup("same")["value"] == 1 and table.done("same")
    for key in ("other1", "other2", "old"):
        assert table.lookup(key) is None and not table.done(key)
    assert table.lookup_all(["same", "other1"]) is None
    # a recomputed row replaces the other code's row in the file, with this code's hash
    table.add({"value": 20}, key="other1")
    rows = {r["cell_key"]: r for r in json.loads((tmp_path / "t.json").read_text())}
    assert rows["other1"]["value"] == 20 and rows["other1"]["code_sha"] == sha
    assert rows["other2"]["code_sha"] == "0" * 16  # not recomputed yet: kept as it was
    # without resume nothing is said (nothing is reused)
    ResultTable(out)
    assert "other code" not in capsys.readouterr().err


def test_reuse_other_code_keeps_them_marked(tmp_path, capsys):
    sha = code_sha()
    out = _file_with_rows(tmp_path, [{"cell_key": "same", "value": 1, "code_sha": sha},
                                     {"cell_key": "other", "value": 2, "code_sha": "f" * 16}])
    table = ResultTable(out, resume=True, reuse_other_code=True)
    err = capsys.readouterr().err
    assert "1 rows of" in err and "reusing them" in err
    got = table.lookup("other")
    assert got["value"] == 2 and got["reused"] is True and got["other_code"] is True
    assert "other_code" not in table.lookup("same")
    table.add_reused([got])
    table.add({"value": 5}, key="new")
    rows = {r["cell_key"]: r for r in json.loads((tmp_path / "t.json").read_text())}
    assert rows["other"]["other_code"] is True and rows["other"]["code_sha"] == "f" * 16
    assert rows["new"]["code_sha"] == sha and "other_code" not in rows["new"]


def test_rows_of_this_code_are_reused_as_before(tmp_path, capsys):
    first = ResultTable(tmp_path / "t")
    first.add({"value": 1.0}, key="k")  # the table records the code's hash in rows that lack it
    assert json.loads((tmp_path / "t.json").read_text())[0]["code_sha"] == code_sha()
    again = ResultTable(tmp_path / "t", resume=True)
    assert again.lookup("k")["value"] == 1.0
    assert "other code" not in capsys.readouterr().err


def test_reuse_other_code_is_an_option_of_every_evaluation():
    from gf.evaluation.arguments import add_eval_arguments

    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    assert parser.parse_args(["--ckpt", "x", "--resume", "--reuse-other-code"]).reuse_other_code is True
    assert parser.parse_args(["--ckpt", "x"]).reuse_other_code is False
    assert "--reuse-other-code" in parser.format_help()
