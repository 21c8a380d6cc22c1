"""tools/plot_curves.py: the training step of a row, and a curves plot from a small table."""

import json

import pytest

from tests.tool_modules import load_tool

pc = load_tool("plot_curves")


@pytest.mark.parametrize("row, step", [
    ({"checkpoint": "runs/x/checkpoints/last.ckpt", "step": 6000}, 6000),  # recorded by gf evaluate
    ({"checkpoint": "runs/x/checkpoints/epoch=7-step=500.ckpt"}, 500),  # older rows: from the file name
    ({"checkpoint": "runs/x/checkpoints/epoch=7-step=500.ckpt", "step": 1000}, 1000),  # the recorded step wins
])
def test_step_of(row, step):
    assert pc.step_of(row) == step


def test_step_of_names_the_checkpoint_when_unknown():
    with pytest.raises(ValueError, match="last.ckpt.*no 'step'"):
        pc.step_of({"checkpoint": "runs/x/checkpoints/last.ckpt"})


def test_curves_plot_from_rows(tmp_path, capsys):
    rows = [{"method": m, "solver": "midpoint", "nfe": 20, "guidance": w, "checkpoint": "last.ckpt", "step": s,
             "fd": fd, "agreement": 0.9, "num_samples": 500, "reference": "mnist5k-train[:1000]"}
            for m, fd0 in (("FM-OT", 10.0), ("DDPM", 30.0)) for w in (1.0, 2.0)
            for s, fd in ((2000, fd0 * 1.5), (1000, fd0 * 2))]
    (tmp_path / "rows.json").write_text(json.dumps(rows))
    curves = {pc.line_label(k, None): v for k, v in pc.curves(rows, "fd").items()}
    assert curves["FM-OT (midpoint) NFE 20 w=1.0"] == [(1000, 20.0), (2000, 15.0)]  # sorted by step
    out = pc.main(["--rows", str(tmp_path / "rows.json"), "--metric", "fd", "agreement", "--log",
                   "--out", str(tmp_path / "c.png")])
    assert out.is_file() and out.stat().st_size > 0
    assert "fd\tDDPM (midpoint)\tnfe=20\tw=2.0\tstep=2000\t45" in capsys.readouterr().out


def test_ddim_conventions_are_separate_curves():
    rows = [{"method": "DDPM", "solver": "ddim", "nfe": 20, "guidance": 2.0, "step": s, "ddim_eps": e, "fd": fd}
            for s, e, fd in ((1000, "raw", 30.0), (2000, "raw", 100.0), (1000, "from_x1", 30.0), (2000, "from_x1", 17.0))]
    curves = {pc.line_label(k): v for k, v in pc.curves(rows, "fd").items()}
    assert curves["DDPM (ddim, raw) NFE 20 w=2.0"] == [(1000, 30.0), (2000, 100.0)]
    assert curves["DDPM (ddim, from_x1) NFE 20 w=2.0"] == [(1000, 30.0), (2000, 17.0)]


def test_every_option_the_solver_reads_and_precision_make_curves():
    """A line per series (gf.evaluation.table.series_key): a clipping, a time grid, a temperature, a precision each
    make their own curve; an option the solver does not read (an euler row's leftover temperature) does not."""
    base = {"method": "DDPM", "nfe": 20, "guidance": 2.0, "step": 1000, "precision": "bf16", "fd": 1.0}
    rows = [dict(base, solver="ddim", clip_x1=1.0), dict(base, solver="ddim"),
            dict(base, solver="ddim", time_grid="snr-cosine:200"), dict(base, solver="ancestral", temperature=0.5),
            dict(base, solver="ancestral", temperature=1.0), dict(base, solver="euler", precision="32"),
            dict(base, solver="euler"), dict(base, solver="euler", temperature=0.5)]
    curves = pc.curves(rows, "fd")
    assert len(curves) == len(rows) - 1  # the last two euler rows differ only in a field euler does not read
    names = {pc.line_label(k, curves) for k in curves}
    assert {"DDPM (ddim, clip 1.0, precision bf16) NFE 20 w=2.0", "DDPM (ancestral, T 0.5, precision bf16) NFE 20 w=2.0",
            "DDPM (ddim, grid snr-cosine:200, precision bf16) NFE 20 w=2.0",
            "DDPM (euler, precision 32) NFE 20 w=2.0"} <= names


prs = load_tool("plot_rl_steps")


@pytest.mark.parametrize("row, name", [
    ({"checkpoint": "runs/d4rl/dd/checkpoints/last.ckpt", "solver": "ddim", "ddim_eps": "raw"}, "dd (ddim, raw)"),
    ({"checkpoint": "runs/d4rl/dd/checkpoints/last.ckpt", "solver": "ddim", "ddim_eps": "from_x1"},
     "dd (ddim, from_x1)"),
    ({"checkpoint": "runs/d4rl/dd/checkpoints/last.ckpt", "solver": "ddpm", "ddim_eps": "raw"}, "dd (ddpm)"),
    ({"checkpoint": "runs/d4rl/dd/checkpoints/last.ckpt", "solver": "ddpm", "temperature": 0.5}, "dd (ddpm, T 0.5)"),
    ({"checkpoint": "runs/d4rl/fl/checkpoints/last.ckpt", "solver": "euler", "ddim_eps": None}, "fl (euler)"),
    ({"checkpoint": "x.ckpt", "method": "FM-OT", "solver": "euler"}, "FM-OT (euler)"),
])
def test_rl_steps_line_per_ddim_convention(row, name):
    assert prs.line_name(row) == name


def test_rl_steps_lines_per_guidance_and_temperature():
    rows = [{"checkpoint": "runs/d4rl/dd/checkpoints/last.ckpt", "solver": "ddpm", "temperature": t, "guidance": w,
             "steps": k} for t, w in ((0.5, 1.5), (1.0, 1.5), (0.5, 2.0)) for k in (10, 100)]
    keys = list(dict.fromkeys(prs.line_key(r) for r in rows))  # K is the x axis: one line per (T, w)
    assert [prs.line_name(k, keys) for k in keys] == ["dd (ddpm, T 0.5, w 1.5)", "dd (ddpm, T 1.0, w 1.5)",
                                                      "dd (ddpm, T 0.5, w 2.0)"]


@pytest.mark.parametrize("row, conv", [
    ({"solver": "ddim", "ddim_eps": "raw"}, "raw"), ({"solver": "ddim", "ddim_eps": "from_x1"}, "from_x1"),
    ({"solver": "ddpm", "ddim_eps": "raw"}, None),  # ancestral steps have no DDIM convention
    ({"solver": "midpoint"}, None), ({"solver": "ddim"}, None),  # a row from before ddim_eps was recorded
])
def test_ddim_convention(row, conv):
    from gf.evaluation.table import ddim_convention

    assert ddim_convention(row) == conv
