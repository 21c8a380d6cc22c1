"""docs/extending.md's fifth task, built as a reader would build it: the ``moments`` task's code is taken from the
page, registered, and run end to end on a small toy2d checkpoint, which exercises the task template
(:class:`gf.evaluation.task.EvaluationTask`): the rows and their keys, ``--resume`` (only missing rows are sampled,
and a row sampled alone equals the same row of a whole sweep), the noise fields of a stochastic sampler, errors."""

from __future__ import annotations

import json
import math
import re
import sys

import pytest

from tests.test_cli import CONFIG, ROOT, gf

DOC = ROOT / "docs" / "extending.md"


def moments_code() -> str:
    """The ``mypkg/moments.py`` block of docs/extending.md."""
    blocks = [b for b in re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
              if b.startswith('"""mypkg/moments.py')]
    assert len(blocks) == 1, "docs/extending.md should hold one mypkg/moments.py block"
    return blocks[0]


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    """A toy2d checkpoint of a few steps (its DataModule's validation batches are (x, class label))."""
    root = tmp_path_factory.mktemp("moments")
    gf("fit", "-c", CONFIG, "--trainer.max_steps", 40, "--trainer.val_check_interval", 40,
       "--trainer.default_root_dir", root / "run", "--data.init_args.num_train", 1000,
       "--data.init_args.num_val", 600, cwd=root)
    return root / "run" / "checkpoints"


@pytest.fixture
def moments(tmp_path, monkeypatch):
    """The docs' task, written to ``tmp_path/mypkg/moments.py``, importable and registered as ``moments``."""
    pkg = tmp_path / "mypkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "moments.py").write_text(moments_code())
    monkeypatch.syspath_prepend(str(tmp_path))
    from gf.tasks import _REGISTRY, register_task

    import mypkg.moments

    cls = register_task("moments")(mypkg.moments.MomentsTask)
    measured = []  # the guidance weights of every measure() call
    measure = cls.measure

    def spy(self, cell):
        measured.append([s.label for s in cell.specs])
        return measure(self, cell)

    monkeypatch.setattr(cls, "measure", spy)
    yield cls, measured
    _REGISTRY.pop("moments", None)
    for name in [m for m in sys.modules if m == "mypkg" or m.startswith("mypkg.")]:
        del sys.modules[name]


def evaluate(*args, task="moments"):
    from gf.cli import main

    main(["evaluate", "--task", task, *map(str, args)])


def rows_of(prefix):
    return json.loads(prefix.with_name(prefix.name + ".json").read_text())


def test_the_documented_task_runs_on_the_template(ckpts, moments, tmp_path, capsys):
    cls, measured = moments
    out = tmp_path / "eval" / "moments"
    common = ("--ckpt", ckpts, "--steps", 4, "--num-samples", 200, "--no-progress")
    evaluate(*common, "--guidance", "1,2", "--out", out)
    rows = rows_of(out)
    assert [r["guidance"] for r in rows] == [1.0, 2.0] and measured == [[1.0, 2.0]]  # one sweep: one noise
    printed = capsys.readouterr().out
    assert "mean_error" in printed and "std_error" in printed and "reused" in printed
    for r in rows:
        assert r["task"] == "moments" and r["num_samples"] == 3 * 200 and len(r["reference"]) == 16
        assert r["solver"] == "midpoint" and r["steps"] == 4 and r["nfe"] == 8  # configs/toy2d.yaml's solver
        assert math.isfinite(r["mean_error"]) and r["mean_error"] >= 0 and r["std_error"] >= 0
        assert r["weights_sha256"] and r["step"] == 40 and r["device"] == "cpu" and r["cell_key"]
        assert "batch_size" not in r and "noise_device" not in r  # the root stream: any batch size, any device
        assert r["reused"] is False
    assert rows[0]["mean_error"] != rows[1]["mean_error"]  # guidance moves the samples

    # --resume reuses the rows of w = 1, 2 and samples only w = 3 (here by the task's import path)
    measured.clear()
    evaluate(*common, "--guidance", "1,2,3", "--out", out, "--resume", task="mypkg.moments:MomentsTask")
    again = rows_of(out)
    assert len(again) == 3 and measured == [[3.0]]
    assert [(r["mean_error"], r["std_error"]) for r in again[:2]] == [(r["mean_error"], r["std_error"]) for r in rows]
    # ... and the row sampled alone is the row of a sweep of all three weights: each spec's row is its own
    evaluate(*common, "--guidance", "1,2,3", "--out", tmp_path / "whole")
    whole = {r["guidance"]: r for r in rows_of(tmp_path / "whole")}
    (resumed,) = [r for r in again if r["guidance"] == 3.0]
    assert resumed["mean_error"] == whole[3.0]["mean_error"] and resumed["std_error"] == whole[3.0]["std_error"]

    # a stochastic sampler's rows are keyed on what its injected noise depends on: the batch size and the device
    sde = ("--solver", "sde", "--temperature", 0.5, "--guidance", 2, "--out", tmp_path / "sde")
    evaluate(*common, *sde, "--batch-size", 250)
    (row,) = rows_of(tmp_path / "sde")
    assert row["solver"] == "sde" and row["temperature"] == 0.5 and row["batch_size"] == 250
    assert row["noise_device"] == "cpu"
    measured.clear()
    evaluate(*common, *sde, "--batch-size", 250, "--resume")
    evaluate(*common, *sde, "--batch-size", 300, "--resume")
    assert measured == [[2.0]]  # only the other batch size was sampled
    assert sorted(r["batch_size"] for r in rows_of(tmp_path / "sde")) == [250, 300]


def test_the_documented_task_refuses_bad_options(ckpts, moments, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate("--ckpt", ckpts, "--num-samples", 1, "--out", tmp_path / "bad")
    assert e.value.code == 1 and "--num-samples must be >= 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # an option no chosen solver reads, before any sampling
        evaluate("--ckpt", ckpts, "--solver", "euler", "--temperature", 0.5, "--out", tmp_path / "bad")
    assert "--temperature is read by" in capsys.readouterr().err
    assert not list(tmp_path.glob("bad*")) and not moments[1]
