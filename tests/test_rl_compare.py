"""tools/rl_compare.py, the planner comparison's experiment list, run as a command on tables made here: the choice on
validation episodes over training seeds (gf.evaluation.selection, tested on its own in tests/test_selection.py),
the test table and the speedup at equal return, the validation tables and the gf evaluate commands it runs. The
tool is run as a program (its ``__main__``, in this process: one import of gf for all), never imported for its
functions: the library code lives in the package."""

import json
import runpy
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "rl_compare.py"
VAL_SEED, TEST_SEED = 1, 0  # the tool's validation and test episodes


@dataclass
class Run:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def tool(capsys):
    """``tool(*argv, out=...)``: ``python tools/rl_compare.py *argv --out OUT --runs RUNS``, its exit status and
    output (``ok``: it must succeed)."""

    def run(*argv, out: Path | None = None, runs: Path | None = None, ok: bool = True) -> Run:
        dirs = ["--out", str(out), "--runs", str(runs or out.parent / "runs")] if out is not None else []
        argv_before, code, message = sys.argv, 0, ""
        sys.argv = [str(TOOL), *argv, *dirs]
        capsys.readouterr()
        try:
            runpy.run_path(str(TOOL), run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            message = "" if isinstance(e.code, int) or e.code is None else str(e.code)
        finally:
            sys.argv = argv_before
        got = capsys.readouterr()
        result = Run(code, got.out, got.err + message)
        if ok:
            assert result.returncode == 0, result.stderr
        return result

    return run


def _row(solver, k, w, temp, ret, seed=VAL_SEED, replan=4, **extra):
    """A row as gf evaluate writes it: ``temperature`` only for a sampler that reads it (``temp`` not None)."""
    return {"solver": solver, "steps": k, "guidance": w, "seed": seed, "precision": "32", "noise_std": 1.0,
            **({} if temp is None else {"temperature": temp}), "replan_every": replan,
            "normalized_return_mean": ret, "normalized_return_se": 0.01, **extra}


def _test_row(solver, k, w, temp, ret, ms_per_k, **extra):
    return _row(solver, k, w, temp, ret, seed=TEST_SEED, nfe_per_plan=float(k), ms_per_plan=ms_per_k * k,
                dataset_normalized_return=0.12, episodes=20, **extra)


def _write(out, kind, method, seed, rows, step=16000):
    path = out / kind / f"{method}_s{seed}_step{step}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows))


@pytest.fixture
def compare(tmp_path):
    """Validation and test tables of the flow and DDPM-v, training seeds 0 and 1 (the expected numbers below are
    worked out by hand from these)."""
    out = tmp_path / "out"
    # flow: euler w=1.5 (0.30+0.35)/2 = 0.325, w=2 (0.28+0.42)/2 = 0.35 -> w=2; ancestral T=0.25 (0.4+0.3)/2 = 0.35,
    # T=0.5 (0.2+0.6)/2 = 0.4 -> T=0.5, the best sampler at K=10; replanning 1 and one seed's sde are not read
    _write(out, "val", "flow", 0, [_row("euler", 10, 1.5, None, 0.30), _row("euler", 10, 2.0, None, 0.28),
                                   _row("ancestral", 10, 1.5, 0.25, 0.40), _row("ancestral", 10, 1.5, 0.5, 0.20),
                                   _row("euler", 10, 2.0, None, 0.9, replan=1)])
    _write(out, "val", "flow", 1, [_row("euler", 10, 1.5, None, 0.35), _row("euler", 10, 2.0, None, 0.42),
                                   _row("ancestral", 10, 1.5, 0.25, 0.30), _row("ancestral", 10, 1.5, 0.5, 0.60),
                                   _row("sde", 10, 1.0, 0.25, 0.99)])
    # DDPM-v: ddim 0.30, ddpm (0.5+0.3)/2 = 0.4 -> the best sampler
    for s, (ddim, ddpm) in enumerate(((0.30, 0.5), (0.30, 0.3))):
        _write(out, "val", "ddpm_v", s, [_row("ddim", 10, 1.0, None, ddim), _row("ddpm", 10, 1.5, 0.25, ddpm)])
    # test episodes: the flow's ancestral at K = 2, 5 (the setting chosen at K = 10) and 10, its euler at K = 10, a
    # row on another time grid that the choice (uniform) must not read; DDPM-v's ddpm at K = 10 and 100
    for s, (k2, k5, k10, eu) in enumerate(((0.20, 0.40, 0.50, 0.10), (0.30, 0.60, 0.70, 0.20))):
        _write(out, "test", "flow", s, [
            _test_row("ancestral", 2, 1.5, 0.5, k2, 5.0), _test_row("ancestral", 5, 1.5, 0.5, k5, 5.0),
            _test_row("ancestral", 10, 1.5, 0.5, k10, 5.0), _test_row("euler", 10, 2.0, None, eu, 4.0),
            _test_row("ancestral", 10, 1.5, 0.5, 0.99, 5.0, time_grid="snr-cosine:200")])
    for s, (k10, k100) in enumerate(((0.30, 0.50), (0.40, 0.40))):
        _write(out, "test", "ddpm_v", s, [_test_row("ddpm", 10, 1.5, 0.25, k10, 10.0),
                                          _test_row("ddpm", 100, 1.5, 0.25, k100, 10.0)])
    return out


def test_select_and_table_choose_on_validation_and_report_test_over_the_seeds(compare, tool):
    out = compare
    tool("select", "--methods", "flow", "ddpm_v", "--seeds", "0", "1", out=out)
    chosen = json.loads((out / "selected.json").read_text())
    assert list(chosen) == ["flow|euler|10", "flow|ancestral|10", "flow|best|10", "ddpm_v|ddim|10", "ddpm_v|ddpm|10",
                            "ddpm_v|best|10"]  # sde: measured on one seed only, not a candidate
    assert chosen["flow|euler|10"]["guidance"] == 2.0
    assert chosen["flow|euler|10"]["validation_return"] == pytest.approx(0.35)
    assert chosen["flow|ancestral|10"]["temperature"] == 0.5 and chosen["flow|ancestral|10"]["candidates"] == 2
    assert chosen["flow|best|10"]["solver"] == "ancestral" and chosen["ddpm_v|best|10"]["solver"] == "ddpm"
    assert chosen["flow|euler|10"]["training_seeds"] == [0, 1]
    setting = chosen["flow|ancestral|10"]["setting"]  # every spec field but the seed, the grid included
    assert setting["time_grid"] == "uniform" and setting["noise_std"] == 1.0 and "seed" not in setting

    tool("table", "--methods", "flow", "ddpm_v", "--seeds", "0", "1", "--k", "2,5,10,100", out=out)
    rows = json.loads((out / "table_test_step16000.json").read_text())
    got = {(r["method"], r["sampler"], r["steps"]): r for r in rows}
    # the flow's euler at K = 2, 5 and the flow at K = 100 have no test rows: left out
    assert sorted(got) == sorted([("flow", "euler", 10), ("flow", "ancestral", 2), ("flow", "ancestral", 5),
                                  ("flow", "ancestral", 10), ("flow", "best", 2), ("flow", "best", 5),
                                  ("flow", "best", 10), ("ddpm_v", "ddpm", 10), ("ddpm_v", "ddpm", 100),
                                  ("ddpm_v", "best", 10), ("ddpm_v", "best", 100)])
    k5 = got[("flow", "best", 5)]  # (0.4 + 0.6) / 2 = 0.5, s.e. sqrt((0.1^2 + 0.1^2) / 1 / 2) = 0.1
    assert k5["solver"] == "ancestral" and k5["guidance"] == 1.5 and k5["temperature"] == 0.5
    assert k5["return_mean"] == pytest.approx(0.5) and k5["return_se"] == pytest.approx(0.1)
    assert k5["per_seed"] == [0.4, 0.6] and k5["ms_per_plan"] == 25.0 and k5["seeds"] == 2
    assert got[("flow", "best", 10)]["return_mean"] == pytest.approx(0.6)  # not the other grid's 0.99
    assert k5["selected_on"] == "validation episodes (episode seed 1) of training seeds 0,1, K=10"
    assert got[("ddpm_v", "best", 100)]["return_mean"] == pytest.approx(0.45)
    # the speedup: DDPM-v's best mean is K = 100's 0.45 (100 NFE, 1000 ms); the first flow K reaching it is 5
    # (0.5; 5 NFE, 25 ms): 20x the NFE, 40x the time; and the same against DDPM-v's ddpm K = 100 cell
    speed = json.loads((out / "speedup_test_step16000.json").read_text())
    assert speed["ddpm_v_best"]["steps"] == 100 and speed["flow_reaching_it"]["steps"] == 5
    assert speed["nfe_speedup"] == pytest.approx(20.0) and speed["time_speedup"] == pytest.approx(40.0)
    assert speed["flow_best"]["steps"] == 10
    assert speed["against_ddpm_v_k100"]["ddpm"]["flow_reaching_it"]["steps"] == 5
    assert (out / "return_vs_nfe_test_step16000.png").is_file()

    # a selection written before the full setting was recorded matches on (sampler, K, w, T): the two grids' rows
    # of the flow's ancestral K = 10 are then ambiguous, and the tool says so
    for c in chosen.values():
        c.pop("setting")
    (out / "selected.json").write_text(json.dumps(chosen))
    with pytest.raises(ValueError, match="differ in time_grid"):
        tool("table", "--methods", "flow", "--seeds", "0", "1", "--k", "10", out=out)


def test_valtable_rows_per_sampler_and_t_seeds_each_method_has_and_a_side_grid(tmp_path, tool):
    out = tmp_path / "out"
    _write(out, "val", "flow", 0, [_row("euler", 10, 1.0, None, 0.2), _row("euler", 10, 1.5, None, 0.5)])
    _write(out, "val", "flow", 1, [_row("euler", 10, 1.0, None, 0.4)])
    _write(out, "val", "ddpm_v", 0, [dict(_row("ddim", 10, 1.0, None, 0.3), normalized_return_se=0.02)])
    run = tool("valtable", "--methods", "flow", "ddpm_v", "--seeds", "0", "1", "2", "--k", "10", out=out)
    lines = (out / "val_table_K10_seeds012.md").read_text().splitlines()
    assert lines[0].startswith("| method | seeds | sampler | T | w = 1 | w = 1.5 | w = 2 |")
    # flow: seeds 0 and 1 (2 has no rows); w = 1 is their mean +- s.e. (0.3 +- 0.1), w = 1.5 lacks seed 1
    assert lines[2] == ("| flow (FM-OT) | 0,1 | euler | - | **0.300 +- 0.100** | (not run) | (not run) | (not run) | "
                        "(not run) |")
    # DDPM-v: seed 0 only, so its cell is that seed's mean +- s.e. over episodes
    assert lines[3].startswith("| DDPM-v | 0 | ddim | - | **0.300 +- 0.020** |")
    assert len(lines) == 4 and lines[2] in run.stdout
    # another grid's sweep is a side table; its rows per sampler and T, the best w in bold
    rows = [_row("euler", 10, w, None, r, time_grid="snr-cosine:200") for w, r in ((1.0, 0.2), (1.5, 0.3))]
    rows += [_row("ancestral", 10, 2.0, 0.5, 0.4, time_grid="snr-cosine:200")]
    _write(out, "val_snr-cosine200", "flow", 0, rows)
    tool("valtable", "--methods", "flow", "--seeds", "0", "--k", "10", "--time-grid", "snr-cosine:200", out=out)
    lines = (out / "val_snr-cosine200_table_K10_seeds0.md").read_text().splitlines()
    assert lines[2] == ("| flow (FM-OT) | 0 | euler | - | 0.200 +- 0.010 | **0.300 +- 0.010** | (not run) | (not run) | "
                        "(not run) |")
    assert lines[3].startswith("| flow (FM-OT) | 0 | ancestral | 0.5 | (not run) | (not run) | **0.400 +- 0.010** |")
    assert len(lines) == 4  # rows without any cell (ancestral T = 0.25, 1; sde) are left out


def test_rows_of_two_checkpoints_need_the_checkpoint_to_tell_them_apart(tmp_path, tool):
    out = tmp_path / "out"
    _write(out, "val", "flow", 0, [dict(_row("euler", 10, 1.0, None, 0.9), weights_sha256="old"),
                                   dict(_row("euler", 10, 1.5, None, 0.3), weights_sha256="new")])
    run = tool("select", "--methods", "flow", "--seeds", "0", out=out, ok=False)
    assert run.returncode != 0 and "holds rows of 2 checkpoints" in run.stderr


def _checkpoint(tmp_path, run):
    ckpts = tmp_path / "runs" / run / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "epoch=5-step=16000.ckpt").write_bytes(b"")  # only found, never loaded, by a dry run


def test_test_samplers_best_runs_the_sampler_chosen_on_validation_once(tmp_path, tool):
    """``--samplers best,ddpm`` where validation chose ddpm: one gf evaluate per K, with the chosen (w, T); K = 100 takes
    the setting of the nearest validated K (10)."""
    out = tmp_path / "out"
    out.mkdir()
    chosen = {"ddpm_v|ddpm|10": {"method": "ddpm_v", "solver": "ddpm", "steps": 10, "guidance": 1.5,
                                 "temperature": 0.25, "validation_return": 0.3},
              "ddpm_v|sde|10": {"method": "ddpm_v", "solver": "sde", "steps": 10, "guidance": 2.0,
                                "temperature": 0.5, "validation_return": 0.2}}
    chosen["ddpm_v|best|10"] = {**chosen["ddpm_v|ddpm|10"], "sampler_choice": "best on validation"}
    (out / "selected.json").write_text(json.dumps(chosen))
    _checkpoint(tmp_path, "hopper_medium_diffusion_v_cpu")
    run = tool("test", "--methods", "ddpm_v", "--seeds", "0", "--k", "10,100", "--samplers", "best,ddpm", "--dry-run",
               out=out)
    lines = run.stdout.strip().splitlines()
    assert len(lines) == 2
    for line, k in zip(lines, (10, 100)):
        assert "--solver ddpm " in line and f"--steps {k} " in line and "--guidance 1.5 " in line
        assert "--temperature 0.25" in line and "--seed 0 " in line and "--time-grid" not in line


def test_validate_runs_gf_evaluate_per_sampler_and_another_grid_writes_a_side_table(tmp_path, tool):
    out = tmp_path / "out"
    _checkpoint(tmp_path, "hopper_medium_flow_cpu")
    run = tool("validate", "--methods", "flow", "--seeds", "0", "--k", "10", "--dry-run", "--time-grid", "snr-cosine",
               out=out)
    lines = run.stdout.strip().splitlines()
    assert len(lines) == 3  # euler, ancestral, sde
    for line, solver in zip(lines, ("euler", "ancestral", "sde")):
        assert f"--solver {solver} " in line and "--time-grid snr-cosine:200" in line and "--seed 1 " in line
        assert str(out / "val_snr-cosine200" / "flow_s0_step16000") in line
    assert "--temperature" not in lines[0] and "--temperature 0.25,0.5,1.0" in lines[1]
    line = tool("validate", "--methods", "flow", "--seeds", "0", "--k", "10", "--dry-run", out=out).stdout.splitlines()[0]
    assert "--time-grid" not in line and str(out / "val" / "flow_s0_step16000") in line


@pytest.mark.parametrize("argv, match", [(["select", "--time-grid", "sway"], "for validate and valtable only"),
                                         (["validate", "--time-grid", "linear"], "--time-grid: time grid 'linear'")])
def test_bad_grids_are_refused_with_the_option(argv, match, tool):
    run = tool(*argv, ok=False)
    assert run.returncode == 2 and match in run.stderr
