"""tools/rl_compare.py: the selection rule on validation rows, the speedup at equal return, and the commands it runs."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import rl_compare  # noqa: E402


def _row(solver, k, w, temp, ret, seed=rl_compare.VAL_SEED, replan=4):
    return {"solver": solver, "steps": k, "guidance": w, "temperature": temp, "normalized_return_mean": ret,
            "seed": seed, "replan_every": replan}


def _write(out, kind, method, seed, rows, step=16000):
    path = rl_compare.table_path(out, kind, method, seed, step).with_suffix(".json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows))


def _args(tmp_path, *argv):
    return rl_compare.parse_args([*argv, "--out", str(tmp_path / "out"), "--runs", str(tmp_path / "runs")])


def test_select_takes_the_best_mean_over_seeds_per_sampler_and_k(tmp_path):
    out = tmp_path / "out"
    # seed 0 prefers w = 1.5, seed 1 prefers w = 2; the mean over both prefers w = 2 (0.35 against 0.325)
    _write(out, "val", "flow", 0, [_row("euler", 10, 1.5, None, 0.30), _row("euler", 10, 2.0, None, 0.28),
                                   _row("ancestral", 10, 1.5, 0.25, 0.40), _row("ancestral", 10, 1.5, 0.5, 0.20),
                                   _row("euler", 10, 2.0, None, 0.9, replan=1)])  # another replanning: not read
    _write(out, "val", "flow", 1, [_row("euler", 10, 1.5, None, 0.35), _row("euler", 10, 2.0, None, 0.42),
                                   _row("ancestral", 10, 1.5, 0.25, 0.30), _row("ancestral", 10, 1.5, 0.5, 0.60),
                                   _row("sde", 10, 1.0, 0.25, 0.99)])  # only one seed has it: not a candidate
    args = _args(tmp_path, "select", "--methods", "flow", "--seeds", "0", "1")
    chosen = rl_compare.select(args)
    assert chosen["flow|euler|10"]["guidance"] == 2.0
    assert chosen["flow|euler|10"]["validation_return"] == pytest.approx(0.35)
    assert chosen["flow|ancestral|10"]["temperature"] == 0.5  # (0.2 + 0.6) / 2 = 0.4 > (0.4 + 0.3) / 2
    assert "flow|sde|10" not in chosen
    assert chosen["flow|best|10"]["solver"] == "ancestral"
    assert chosen["flow|euler|10"]["training_seeds"] == [0, 1]  # what the table's selected_on names
    assert rl_compare._selected_on(chosen["flow|euler|10"]) == (
        "validation episodes (episode seed 1) of training seeds 0,1, K=10")
    assert json.loads((out / "selected.json").read_text()) == chosen


def test_valtable_has_a_row_per_sampler_and_temperature_with_the_best_w_in_bold(tmp_path):
    out = tmp_path / "out"
    rows = [dict(_row("euler", 10, w, None, r), normalized_return_se=0.01) for w, r in ((1.0, 0.2), (1.5, 0.3))]
    rows += [dict(_row("ancestral", 10, 2.0, 0.5, 0.4), normalized_return_se=0.02)]
    _write(out, "val_snr-cosine200", "flow", 0, rows)
    table = rl_compare.valtable(_args(tmp_path, "valtable", "--methods", "flow", "--seeds", "0", "--k", "10",
                                      "--time-grid", "snr-cosine:200"))
    lines = table.splitlines()
    assert lines[0].startswith("| method | seeds | sampler | T | w = 1 | w = 1.5 | w = 2 |")
    assert lines[2] == ("| flow (FM-OT) | 0 | euler | - | 0.200 +- 0.010 | **0.300 +- 0.010** | (not run) | (not run) | "
                        "(not run) |")
    assert lines[3].startswith("| flow (FM-OT) | 0 | ancestral | 0.5 | (not run) | (not run) | **0.400 +- 0.020** |")
    assert len(lines) == 4  # rows without any cell (ancestral T = 0.25, 1; sde) are left out
    assert (out / "val_snr-cosine200_table_K10_seeds0.md").read_text() == table


def test_valtable_gives_each_method_the_seeds_it_has_and_the_spread_across_them(tmp_path):
    out = tmp_path / "out"
    _write(out, "val", "flow", 0, [dict(_row("euler", 10, 1.0, None, 0.2), normalized_return_se=0.01),
                                   dict(_row("euler", 10, 1.5, None, 0.5), normalized_return_se=0.01)])
    _write(out, "val", "flow", 1, [dict(_row("euler", 10, 1.0, None, 0.4), normalized_return_se=0.01)])
    _write(out, "val", "ddpm_v", 0, [dict(_row("ddim", 10, 1.0, None, 0.3), normalized_return_se=0.02)])
    table = rl_compare.valtable(_args(tmp_path, "valtable", "--methods", "flow", "ddpm_v", "--seeds", "0", "1", "2",
                                      "--k", "10"))
    lines = table.splitlines()
    # flow: seeds 0 and 1 (2 has no rows); w = 1 is their mean +- s.e. (0.3 +- 0.1), w = 1.5 lacks seed 1
    assert lines[2] == ("| flow (FM-OT) | 0,1 | euler | - | **0.300 +- 0.100** | (not run) | (not run) | (not run) | "
                        "(not run) |")
    # DDPM-v: seed 0 only, so its cell is that seed's mean +- s.e. over episodes
    assert lines[3].startswith("| DDPM-v | 0 | ddim | - | **0.300 +- 0.020** |")
    assert (out / "val_table_K10_seeds012.md").read_text() == table


def test_rows_of_a_retrained_run_are_told_apart_by_their_weights(tmp_path, monkeypatch):
    out = tmp_path / "out"
    old = [dict(_row("euler", 10, 1.0, None, 0.9), weights_sha256="old")]
    new = [dict(_row("euler", 10, w, None, r), weights_sha256="new") for w, r in ((1.0, 0.2), (1.5, 0.3))]
    _write(out, "val", "flow", 0, old + new)
    args = _args(tmp_path, "select", "--methods", "flow", "--seeds", "0")
    # the checkpoint is not here: two checkpoints' rows cannot be told apart
    with pytest.raises(SystemExit, match="rows of 2 checkpoints"):
        rl_compare.select(args)
    # it is here: its weights hash picks its rows (the old run's 0.9 is not its result)
    ckpts = tmp_path / "runs" / "hopper_medium_flow_cpu" / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "epoch=5-step=16000.ckpt").write_bytes(b"")
    monkeypatch.setattr(rl_compare, "weights_of", lambda ckpt: "new")
    chosen = rl_compare.select(args)
    assert chosen["flow|euler|10"]["guidance"] == 1.5 and chosen["flow|euler|10"]["validation_return"] == 0.3
    # one checkpoint's rows and no checkpoint (committed results, runs/ not kept): those rows
    _write(out, "val", "flow", 1, old)
    assert rl_compare.run_rows(_args(tmp_path, "select", "--seeds", "1"), "val", "flow", 1) == old


def test_speedup_is_the_smallest_flow_k_reaching_ddpm_v_best():
    best = [{"method": "ddpm_v", "sampler": "best", "steps": k, "solver": "ddpm", "return_mean": r, "return_se": 0.01,
             "nfe_per_plan": k, "ms_per_plan": 10.0 * k} for k, r in ((10, 0.30), (100, 0.45))]
    best += [{"method": "flow", "sampler": "best", "steps": k, "solver": "ancestral", "return_mean": r,
              "return_se": 0.01, "nfe_per_plan": k, "ms_per_plan": 5.0 * k} for k, r in ((2, 0.2), (5, 0.46), (10, 0.50))]
    out = rl_compare.speedup(best)
    assert out["flow_reaching_it"]["steps"] == 5
    assert out["nfe_speedup"] == pytest.approx(20.0) and out["time_speedup"] == pytest.approx(40.0)
    assert out["flow_best"]["steps"] == 10
    lower = [dict(r, return_mean=0.1) if r["method"] == "flow" else r for r in best]
    assert rl_compare.speedup(lower)["flow_reaching_it"] is None
    assert "against_ddpm_v_k100" not in out  # only 'best' rows: no per-sampler K = 100 row


def test_speedup_against_each_ddpm_v_sampler_at_k100():
    """DDPM-v's best over K may sit below K = 100 (with another sampler): the K = 100 cell of every DDPM-v sampler gets
    its own smallest flow K, from the table's per-sampler rows (not its 'best' rows)."""
    flow = [{"method": "flow", "sampler": "best", "steps": k, "solver": "ancestral", "return_mean": r,
             "return_se": 0.01, "nfe_per_plan": k, "ms_per_plan": 5.0 * k} for k, r in ((2, 0.25), (5, 0.31))]
    ddpm_v = [{"method": "ddpm_v", "sampler": s, "steps": k, "solver": s if s != "best" else "sde", "return_mean": r,
               "return_se": 0.05, "nfe_per_plan": k, "ms_per_plan": 10.0 * k}
              for s, k, r in (("sde", 10, 0.29), ("best", 10, 0.29), ("ddpm", 100, 0.24), ("sde", 100, 0.35))]
    rows = flow + ddpm_v
    out = rl_compare.speedup(rows)
    assert out["ddpm_v_best"]["steps"] == 10 and out["flow_reaching_it"]["steps"] == 5
    assert out["nfe_speedup"] == pytest.approx(2.0)
    k100 = out["against_ddpm_v_k100"]
    assert sorted(k100) == ["ddpm", "sde"]
    assert k100["ddpm"]["flow_reaching_it"]["steps"] == 2 and k100["ddpm"]["nfe_speedup"] == pytest.approx(50.0)
    assert k100["ddpm"]["time_speedup"] == pytest.approx(100.0)
    assert k100["sde"]["flow_reaching_it"] is None and k100["sde"]["ddpm_v"]["return_mean"] == 0.35


def test_test_samplers_best_runs_the_sampler_chosen_on_validation_once(tmp_path, capsys):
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
    ckpts = tmp_path / "runs" / "hopper_medium_diffusion_v_cpu" / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "epoch=5-step=16000.ckpt").write_bytes(b"")
    rl_compare.test(_args(tmp_path, "test", "--methods", "ddpm_v", "--seeds", "0", "--k", "10,100", "--samplers",
                          "best,ddpm", "--dry-run"))
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    for line, k in zip(lines, (10, 100)):
        assert "--solver ddpm " in line and f"--steps {k} " in line and "--guidance 1.5 " in line
        assert "--temperature 0.25" in line and "--seed 0 " in line


def test_validate_runs_gf_evaluate_per_sampler_and_another_grid_writes_a_side_table(tmp_path, capsys):
    ckpts = tmp_path / "runs" / "hopper_medium_flow_cpu" / "checkpoints"
    ckpts.mkdir(parents=True)
    (ckpts / "epoch=5-step=16000.ckpt").write_bytes(b"")
    args = _args(tmp_path, "validate", "--methods", "flow", "--seeds", "0", "--k", "10", "--dry-run",
                 "--time-grid", "snr-cosine")
    rl_compare.validate(args)
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3  # euler, ancestral, sde
    for line, solver in zip(lines, ("euler", "ancestral", "sde")):
        assert f"--solver {solver} " in line and "--time-grid snr-cosine:200" in line and "--seed 1 " in line
        assert str(tmp_path / "out" / "val_snr-cosine200" / "flow_s0_step16000") in line
    assert "--temperature" not in lines[0] and "--temperature 0.25,0.5,1.0" in lines[1]
    uniform = _args(tmp_path, "validate", "--methods", "flow", "--seeds", "0", "--k", "10", "--dry-run")
    rl_compare.validate(uniform)
    line = capsys.readouterr().out.splitlines()[0]
    assert "--time-grid" not in line and str(tmp_path / "out" / "val" / "flow_s0_step16000") in line


@pytest.mark.parametrize("argv, match", [(["select", "--time-grid", "sway"], "for validate and valtable only"),
                                         (["validate", "--time-grid", "linear"], "--time-grid: time grid 'linear'")])
def test_bad_grids_are_refused_with_the_option(argv, match):
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "rl_compare.py"), *argv], capture_output=True, text=True)
    assert run.returncode == 2 and match in run.stderr
