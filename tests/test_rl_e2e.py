"""``gf fit`` with a shipped RL config (shrunk) on a small real Hopper file, then ``gf evaluate --task rl``."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import yaml

from tests.test_cli import ROOT, gf

gym = pytest.importorskip("gymnasium")
pytestmark = pytest.mark.slow


def random_hopper_file(path, transitions=800, seed=0):
    """Random-action Hopper-v5 episodes in the D4RL layout (real MuJoCo transitions, no policy)."""
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for i in range(transitions):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        last = i == transitions - 1
        for k, v in zip(cols, (obs, a, r, term, trunc or (last and not term))):
            cols[k].append(v)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    with h5py.File(path, "w") as f:
        for k, v in cols.items():
            f.create_dataset(k, data=np.asarray(v, dtype=bool if k in ("terminals", "timeouts") else np.float32))
        f.attrs["env_id"] = "Hopper-v5"
    return path


def tiny_config(method: str, data: str, run: str, tmp_path) -> str:
    cfg = yaml.safe_load((ROOT / "configs" / "d4rl" / f"hopper_medium_{method}_cpu.yaml").read_text())
    cfg["trainer"].update(max_steps=6, val_check_interval=3, limit_val_batches=1, default_root_dir=run,
                          enable_progress_bar=False, log_every_n_steps=1)
    cfg["trainer"]["callbacks"][1]["init_args"]["every_n_train_steps"] = 3
    cfg["trainer"]["callbacks"][2]["init_args"].update(every_n_steps=3, episodes=1, max_episode_steps=3,
                                                          sampling={"steps": 2})
    cfg["model"]["init_args"]["net"]["init_args"].update(dim=8, dim_mults=[1, 2])
    cfg["model"]["init_args"]["idm_hidden"] = 16
    cfg["data"]["init_args"].update(path=data, horizon=8, batch_size=16)
    if method == "diffusion":
        cfg["model"]["init_args"]["scheduler"]["init_args"]["num_timesteps"] = 20
        cfg["model"]["init_args"]["sampling"]["steps"] = 20
    out = tmp_path / f"{method}.yaml"
    out.write_text(yaml.safe_dump(cfg))
    return str(out)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return str(random_hopper_file(tmp_path_factory.mktemp("d4rl") / "hopper-random.hdf5"))


@pytest.mark.parametrize("method", ["flow", "diffusion"])
def test_fit_then_evaluate(method, data, tmp_path):
    run = tmp_path / "run"
    config = tiny_config(method, data, str(run), tmp_path)
    gf("fit", "-c", config, cwd=tmp_path)
    assert (run / "checkpoints" / "last.ckpt").exists()
    events = list((run / "logs").rglob("events.out.tfevents*"))
    assert events  # TensorBoard; the rollout callback's scalar is checked below
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for e in events:
        acc = EventAccumulator(str(e))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
    assert "rl/normalized_return" in tags and "val/idm_loss" in tags

    out = tmp_path / "eval"
    solver = (["--solver", "ddpm,ddim", "--temperature", "0.1,0.5"] if method == "diffusion" else
              ["--solver", "euler,ancestral,sde", "--temperature", "0.5"])
    args = ["evaluate", "--task", "rl", "--ckpt", run, "--episodes", 2, "--max-episode-steps", 5, "--guidance",
            "1,2", "--steps", 2, "--replan-every", 1, "--out", out, "--no-progress", *solver]  # a plan every step
    gf(*args, cwd=tmp_path)
    rows = json.loads((tmp_path / "eval.json").read_text())
    per_w = 3  # diffusion: ddpm at 2 temperatures + ddim; flow: euler, ancestral, sde
    assert len(rows) == 2 * per_w
    assert (tmp_path / "eval.csv").read_text().count("\n") == len(rows) + 1
    for r in rows:
        assert r["method"] == method and r["env"] == "Hopper-v5" and r["episodes"] == 2
        assert r["nfe_per_plan"] == 2 and r["plans"] == 5 and r["mean_length"] <= 5
        assert np.isfinite(r["normalized_return_mean"]) and np.isfinite(r["dataset_normalized_return"])
        assert r["ref_scores"] == "d4rl" and r["ref_min"] == pytest.approx(-20.272305)
        assert len(r["raw_returns"]) == 2 and len(r["lengths"]) == 2  # lists, in JSON too
        raw = np.array(r["raw_returns"], dtype=float)
        assert r["normalized_return_mean"] == pytest.approx(((raw + 20.272305) / (3234.3 + 20.272305)).mean(), abs=1e-3)
    if method == "diffusion":
        assert {(r["solver"], r.get("temperature")) for r in rows} == {("ddpm", 0.1), ("ddpm", 0.5), ("ddim", None)}
    else:
        assert {(r["solver"], r.get("temperature")) for r in rows} == {("euler", None), ("ancestral", 0.5), ("sde", 0.5)}
        # the planner takes a time grid per call: here the DDPM baseline's noise levels on the flow's path
        grid_out = tmp_path / "grid"
        gf("evaluate", "--task", "rl", "--ckpt", run, "--episodes", 1, "--max-episode-steps", 5, "--steps", 2,
           "--guidance", 2, "--solver", "ancestral", "--time-grid", "snr-cosine:200", "--out", grid_out, "--no-progress", cwd=tmp_path)
        (grid_row,) = json.loads((tmp_path / "grid.json").read_text())
        assert grid_row["time_grid"] == "snr-cosine:200" and grid_row["nfe_per_plan"] == 2
    # no sampler or planning flags: one cell, planned as the checkpoint's config says (its sampling and planning)
    cfg = yaml.safe_load(open(config).read())["model"]["init_args"]
    gf("evaluate", "--task", "rl", "--ckpt", run, "--episodes", 1, "--max-episode-steps", 5, "--out", tmp_path / "own",
       "--no-progress", cwd=tmp_path)
    (own,) = json.loads((tmp_path / "own.json").read_text())
    for key, value in cfg["sampling"].items():
        assert own[key] == pytest.approx(value) if isinstance(value, float) else own[key] == value, key
    assert own["replan_every"] == cfg.get("planning", {}).get("replan_every", 1)
    assert own["rtg"] == cfg.get("planning", {}).get("rtg", 0.8)
    # --resume skips every cell already written
    gf(*args, "--resume", cwd=tmp_path)
    assert len(json.loads((tmp_path / "eval.json").read_text())) == len(rows)
    # ... of the same weights: weights retrained at the same path and step are recomputed
    assert {r["step"] for r in rows} == {6}
    import torch

    last = run / "checkpoints" / "last.ckpt"
    state = torch.load(last, weights_only=False)
    state["gf_rl"]["idm_best"] = {k: v + 0.01 for k, v in state["gf_rl"]["idm_best"].items()}  # another acting IDM
    torch.save(state, last)
    gf(*args, "--resume", cwd=tmp_path)
    again = json.loads((tmp_path / "eval.json").read_text())
    assert len(again) == 2 * len(rows) and len({r["weights_sha256"] for r in again}) == 2
    assert all(not r["reused"] for r in again)


def test_evaluate_errors(data, tmp_path):
    run = tmp_path / "run"
    gf("fit", "-c", tiny_config("flow", data, str(run), tmp_path), "--trainer.max_steps", 2, cwd=tmp_path)
    proc = gf("evaluate", "--task", "rl", "--ckpt", run, "--solver", "euler", "--temperature", "0.5", "--episodes", 1,
              cwd=tmp_path, check=False)
    from gf.sampling import readers

    expected = f"--temperature is read by the {', '.join(readers('temperature'))} sampler(s), not by --solver euler"
    assert "ancestral" in readers("temperature") and "euler" not in readers("temperature")
    assert proc.returncode != 0 and expected in proc.stderr
    proc = gf("evaluate", "--task", "rl", "--ckpt", run, "--env", "NoSuchEnv-v0", "--episodes", 1, cwd=tmp_path,
              check=False)
    assert proc.returncode != 0 and "NoSuchEnv-v0" in proc.stderr
