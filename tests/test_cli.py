"""End to end through the ``gf`` command (subprocesses, as a user runs it)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "toy2d.yaml"


def gf(*args, cwd, check=True, env=None):
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", **(env or {})}
    proc = subprocess.run([sys.executable, "-m", "gf.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=env, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"gf {' '.join(map(str, args))} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run = tmp_path_factory.mktemp("toy2d")
    gf("fit", "-c", CONFIG, "--trainer.max_steps", 60, "--trainer.val_check_interval", 30,
       "--trainer.default_root_dir", run / "run", "--data.init_args.num_train", 2000, cwd=run)
    return run


def test_fit_writes_checkpoint_and_config_is_untouched(trained):
    before = CONFIG.read_text()
    last = trained / "run" / "checkpoints" / "last.ckpt"
    assert last.is_file()
    ckpt = torch.load(last, weights_only=True)
    assert ckpt["global_step"] == 60 and "current_model_state" in ckpt
    assert (trained / "run" / "logs").is_dir()
    assert CONFIG.read_text() == before


def test_resume_from_last(trained):
    gf("fit", "-c", CONFIG, "--trainer.max_steps", 90, "--trainer.val_check_interval", 30,
       "--trainer.default_root_dir", trained / "run", "--data.init_args.num_train", 2000, "--ckpt_path", "last",
       cwd=trained)
    assert torch.load(trained / "run" / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 90


def test_fresh_run_does_not_overwrite_checkpoints(trained):
    gf("fit", "-c", CONFIG, "--trainer.max_steps", 10, "--trainer.default_root_dir", trained / "run",
       "--data.init_args.num_train", 2000, cwd=trained)
    ckpts = trained / "run" / "checkpoints"
    assert torch.load(ckpts / "last.ckpt", weights_only=True)["global_step"] == 90  # kept
    assert torch.load(ckpts / "last-v1.ckpt", weights_only=True)["global_step"] == 10


def test_sample_writes_png_and_samples(trained):
    out = trained / "samples.npz"
    proc = gf("sample", "--ckpt", trained / "run" / "checkpoints" / "last.ckpt", "--guidance", "1,2,3,4",
              "--num-samples", 50, "--steps", 5, "--solver", "heun", "--out", out, cwd=trained)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["nfe"] == [10, 10, 10, 10] and summary["guidance"] == [1.0, 2.0, 3.0, 4.0]
    data = dict(__import__("numpy").load(out))
    assert data["samples"].shape == (4, 150, 2) and sorted(set(data["cond"].tolist())) == [0, 1, 2]
    png = out.with_suffix(".png")
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_misspelled_key_names_the_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(CONFIG.read_text().replace("p_uncond:", "p_uncnd:"))
    proc = gf("fit", "-c", bad, "--trainer.max_steps", 1, cwd=tmp_path, check=False)
    assert proc.returncode != 0 and "p_uncnd" in proc.stderr
    proc = gf("fit", "-c", CONFIG, "--model.init_args.sampling.stpes", 3, "--trainer.max_steps", 1, cwd=tmp_path,
              check=False)
    assert proc.returncode != 0 and "GuidedFlowModule sampling: SampleSpec has no field(s) ['stpes']" in proc.stderr
    # the former sample_* arguments are gone: refused with the arguments the module takes
    proc = gf("fit", "-c", CONFIG, "--model.init_args.sample_steps", 3, "--trainer.max_steps", 1, cwd=tmp_path,
              check=False)
    assert proc.returncode != 0 and "--model.init_args.sample_steps (command line): unknown key" in proc.stderr
    assert "sampling" in proc.stderr


def test_interpolation_follows_command_line_overrides(tmp_path):
    proc = gf("fit", "-c", CONFIG, "--data.init_args.num_components", 5, "--print_config", cwd=tmp_path)
    assert "num_classes: 5" in proc.stdout and "dirpath: runs/toy2d/checkpoints" in proc.stdout


def test_evaluate_unknown_task_lists_known(tmp_path):
    proc = gf("evaluate", "--task", "nope", cwd=tmp_path, check=False)
    assert proc.returncode != 0 and "unknown task 'nope'" in proc.stderr and "toy2d" in proc.stderr


def test_sample_takes_guidance_schedules(trained):
    out = trained / "sched.pt"
    proc = gf("sample", "--ckpt", trained / "run" / "checkpoints", "--guidance", "1,interval:3:0.2:0.8",
              "--num-samples", 20, "--steps", 5, "--solver", "euler", "--out", out, cwd=trained)
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["guidance"] == [1.0, "interval:3:0.2:0.8"] and summary["nfe"] == [5, 5]
    data = torch.load(out, weights_only=False)
    assert data["meta"]["guidance"] == [1.0, "interval:3:0.2:0.8"] and torch.isnan(data["guidance"][1])
    assert "sampling" in proc.stderr or "gf sample" in proc.stderr  # the progress bar
    bad = gf("sample", "--ckpt", trained / "run" / "checkpoints", "--guidance", "interval:3:0.8", cwd=trained,
             check=False)
    assert bad.returncode == 2 and "interval takes 3 numbers" in bad.stderr


def test_sample_in_bf16(trained):
    outs = {}
    for precision in ("32", "bf16"):
        outs[precision] = trained / f"p{precision}.pt"
        proc = gf("sample", "--ckpt", trained / "run" / "checkpoints", "--guidance", "2", "--num-samples", 30,
                  "--steps", 4, "--solver", "euler", "--precision", precision, "--out", outs[precision], cwd=trained)
        assert json.loads(proc.stdout.strip().splitlines()[-1])["precision"] == precision
    x32, x16 = (torch.load(outs[p], weights_only=False)["samples"] for p in ("32", "bf16"))
    rel = float((x16 - x32).norm() / x32.norm())
    assert 0 < rel < 0.05, rel  # the same noise; bf16 rounding only
    bad = gf("sample", "--ckpt", trained / "run" / "checkpoints", "--precision", "fp16", cwd=trained, check=False)
    assert bad.returncode == 2 and "--precision: invalid choice: 'fp16'" in bad.stderr


def test_evaluate_toy2d(trained):
    out = trained / "eval"
    gf("evaluate", "--task", "toy2d", "--ckpt", trained / "run" / "checkpoints" / "last.ckpt",
       "--guidance", "1,3", "--steps", "4,8", "--num-samples", 100, "--out", out, cwd=trained)
    rows = json.loads(out.with_suffix(".json").read_text())
    assert [(r["guidance"], r["steps"], r["nfe"]) for r in rows] == [(1.0, 4, 8), (3.0, 4, 8), (1.0, 8, 16), (3.0, 8, 16)]
    assert all(0.0 <= r["class_agreement"] <= 1.0 for r in rows)
    assert out.with_suffix(".csv").is_file()


def test_predict_writes_samples(trained):
    gf("predict", "-c", CONFIG, "--trainer.default_root_dir", trained / "run", "--data.init_args.num_val", 300,
       "--ckpt_path", trained / "run" / "checkpoints" / "last.ckpt", cwd=trained)
    pred = torch.load(trained / "run" / "predictions_rank0.pt", weights_only=False)
    assert pred["samples"].shape == (300, 2) and pred["cond"].shape == (300,) and pred["nfe"] == [40, 40]
    # the config's sampling: {solver: midpoint, steps: 20}, recorded with the samples
    assert (pred["solver"], pred["steps"], pred["guidance"]) == ("midpoint", 20, 1.0)
    assert pred["sampling"]["solver"] == "midpoint" and pred["sampling"]["steps"] == 20


def test_usage_lists_every_subcommand(tmp_path):
    proc = gf("--help", cwd=tmp_path)
    for word in ("fit", "validate", "test", "predict", "sample", "evaluate", "toy2d"):
        assert word in proc.stdout


def test_ddpm_config_trains_and_samples(tmp_path):
    cfg = ROOT / "configs" / "toy2d_ddpm.yaml"
    gf("fit", "-c", cfg, "--trainer.max_steps", 20, "--data.init_args.num_train", 1000, cwd=tmp_path)
    ckpts = tmp_path / "runs" / "toy2d_ddpm" / "checkpoints"
    for solver, steps, nfe in [("ddpm", 10, 10), ("ddim", 10, 10), ("heun", 5, 10)]:
        out = tmp_path / f"{solver}.pt"
        proc = gf("sample", "--ckpt", ckpts, "--num-samples", 20, "--guidance", "1,2", "--solver", solver,
                  "--steps", steps, "--out", out, cwd=tmp_path)
        assert json.loads(proc.stdout.strip().splitlines()[-1])["nfe"] == [nfe, nfe]
        assert torch.isfinite(torch.load(out, weights_only=False)["samples"]).all()


def test_thread_setting_is_validated(tmp_path):
    proc = gf("--help", cwd=tmp_path, check=False, env={"GF_NUM_THREADS": "two"})
    assert proc.returncode != 0 and "GF_NUM_THREADS" in proc.stderr
    assert gf("--help", cwd=tmp_path, env={"GF_NUM_THREADS": "1"}).returncode == 0


def test_gf_sample_refuses_a_bad_out_before_it_loads_or_samples(tmp_path, capsys):
    """A wrong --out suffix is said at once (it used to be said after the whole sweep had been sampled)."""
    import pytest

    from gf import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["sample", "--ckpt", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "s")])
    assert e.value.code == 1 and "must end in .pt or .npz" in capsys.readouterr().err
