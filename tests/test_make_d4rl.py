"""tools/make_d4rl_dataset.py with tiny settings: D4RL layout, episode structure, policy cache reuse, determinism."""

import contextlib
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.tool_modules import load_tool

pytest.importorskip("gymnasium")
pytest.importorskip("stable_baselines3")
h5py = pytest.importorskip("h5py")
torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "make_d4rl_dataset.py"
mk = load_tool("make_d4rl_dataset")

TINY = ["--env", "Hopper-v5", "--seed", "0", "--ppo-steps", "4096", "--eval-episodes", "2", "--no-progress"]
N = 1500
ATTRS = ("env_id", "kind", "seed", "ppo_steps", "transitions", "policy_return", "policy_normalized_return",
         "dataset_return", "gymnasium_version", "mujoco_version", "sb3_version", "created_by")


def run_main(*args) -> str:
    buf = io.StringIO()
    threads = torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(buf):
            mk.main([*TINY, *map(str, args)])
    finally:
        torch.set_num_threads(threads)
    return buf.getvalue()


def load(path) -> tuple[dict, dict]:
    with h5py.File(path, "r") as f:
        data = {k: f[k][()] for k in (*mk.KEYS, "infos/qpos", "infos/qvel")}
        return data, dict(f.attrs)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    d = tmp_path_factory.mktemp("d4rl")
    pol = d / "policies"
    log1 = run_main("--kind", "medium", "--transitions", N, "--out", d / "a" / "medium.hdf5", "--policy-dir", pol)
    stamps = {p.name: p.stat().st_mtime_ns for p in pol.glob("*.zip")}
    stamps[mk.TRANSITIONS_FILE] = (pol / mk.TRANSITIONS_FILE).stat().st_mtime_ns
    log2 = run_main("--kind", "medium-replay", "--transitions", N, "--out", d / "a" / "replay.hdf5", "--policy-dir", pol)
    return {"dir": d, "pol": pol, "log1": log1, "log2": log2, "stamps": stamps}


@pytest.mark.parametrize("name,kind", [("medium.hdf5", "medium"), ("replay.hdf5", "medium-replay")])
def test_layout_and_episodes(made, name, kind):
    data, attrs = load(made["dir"] / "a" / name)
    n = len(data["rewards"])
    assert 0 < n <= N and (kind != "medium" or n == N)
    for k, dt, shape in [("observations", np.float32, (n, 11)), ("next_observations", np.float32, (n, 11)),
                         ("actions", np.float32, (n, 3)), ("rewards", np.float32, (n,)),
                         ("terminals", np.bool_, (n,)), ("timeouts", np.bool_, (n,)),
                         ("infos/qpos", np.float32, (n, 6)), ("infos/qvel", np.float32, (n, 6))]:
        assert data[k].dtype == dt and data[k].shape == shape, k
    assert set(ATTRS) <= set(attrs)
    assert attrs["kind"] == kind and attrs["env_id"] == "Hopper-v5" and attrs["transitions"] == n
    assert attrs["created_by"] == "gf tools/make_d4rl_dataset.py"
    assert math.isclose(attrs["policy_normalized_return"], mk.normalize("Hopper-v5", attrs["policy_return"]))
    assert np.isfinite(data["rewards"]).all() and np.isfinite(data["observations"]).all()
    assert np.abs(data["actions"]).max() <= 1.0  # the clipped action that went into env.step
    end = data["terminals"] | data["timeouts"]
    assert end[-1], "the last episode must end in terminals | timeouts"
    inside = np.flatnonzero(~end[:-1])
    np.testing.assert_array_equal(data["next_observations"][inside], data["observations"][inside + 1])
    assert not (data["terminals"] & data["timeouts"]).any()
    rets = np.split(data["rewards"], np.flatnonzero(end)[:-1] + 1)
    assert attrs["episodes"] == len(rets) and attrs["complete_episodes"] in (len(rets), len(rets) - 1)
    if attrs["complete_episodes"]:
        complete = rets[:attrs["complete_episodes"]]
        assert math.isclose(attrs["dataset_return"], np.mean([r.sum(dtype=np.float64) for r in complete]),
                            rel_tol=1e-5)


def test_medium_replay_reuses_the_cached_policies(made):
    pol = made["pol"]
    assert "trained PPO" in made["log1"] and "trained PPO" not in made["log2"]
    assert "reusing trained policies" in made["log2"]
    now = {p.name: p.stat().st_mtime_ns for p in pol.glob("*.zip")}
    now[mk.TRANSITIONS_FILE] = (pol / mk.TRANSITIONS_FILE).stat().st_mtime_ns
    assert now == made["stamps"]
    manifest = json.loads((pol / mk.MANIFEST).read_text())
    assert len(manifest["checkpoints"]) == 11 and manifest["checkpoints"][0]["step"] == 409
    assert len(manifest["evaluations"]["2"]) == 11
    # the replay is the start of PPO's recorded training transitions, cut at the medium checkpoint
    data, attrs = load(made["dir"] / "a" / "replay.hdf5")
    medium_step = int(attrs["policy_checkpoint_step"][0])
    assert attrs["transitions"] == min(N, medium_step)
    with np.load(pol / mk.TRANSITIONS_FILE) as f:
        n = attrs["transitions"]
        np.testing.assert_array_equal(data["observations"], f["observations"][:n])
        np.testing.assert_array_equal(data["actions"], f["actions"][:n])


def test_same_seed_same_arrays(made):
    d = made["dir"]
    run_main("--kind", "medium", "--transitions", N, "--out", d / "b" / "medium.hdf5", "--policy-dir", made["pol"])
    a, _ = load(d / "a" / "medium.hdf5")
    b, _ = load(d / "b" / "medium.hdf5")
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_ppo_training_is_deterministic(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            m1 = mk.train("Hopper-v5", 3, 2048, tmp_path / "p1", progress=False)
            m2 = mk.train("Hopper-v5", 3, 2048, tmp_path / "p2", progress=False)
    finally:
        torch.set_num_threads(threads)
    assert [c["step"] for c in m1["checkpoints"]] == [c["step"] for c in m2["checkpoints"]]
    with np.load(tmp_path / "p1" / mk.TRANSITIONS_FILE) as f1, np.load(tmp_path / "p2" / mk.TRANSITIONS_FILE) as f2:
        assert len(f1["rewards"]) == 2048
        for k in f1.files:
            np.testing.assert_array_equal(f1[k], f2[k], err_msg=k)
    p1 = mk.load_policy(tmp_path / "p1", m1["checkpoints"][-1]).policy.state_dict()
    p2 = mk.load_policy(tmp_path / "p2", m2["checkpoints"][-1]).policy.state_dict()
    assert all(torch.equal(p1[k], p2[k]) for k in p1)


def test_choose_medium_and_normalize():
    assert mk.choose_medium([0.0, 10.0, 40.0, 90.0]) == 2
    assert mk.choose_medium([5.0, 5.0, 15.0]) == 0
    assert math.isclose(mk.normalize("Hopper-v5", 3234.3), 1.0)
    assert math.isclose(mk.normalize("HalfCheetah-v5", -280.178953), 0.0)
    assert mk.family("Walker2d-v5") == "walker2d" and math.isnan(mk.normalize("Ant-v5", 100.0))


@pytest.mark.parametrize("args,option", [(["--kind", "bogus"], "--kind"), (["--kind", "medium", "--transitions", "0"],
                                         "--transitions"), (["--kind", "medium", "--env", "NoSuchEnv-v5"], "--env")])
def test_clear_errors(tmp_path, args, option):
    argv = ["--env", "Hopper-v5", "--out", str(tmp_path / "x.hdf5"), *args]
    r = subprocess.run([sys.executable, str(TOOL), *argv], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert option in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.hdf5").exists()


def test_medium_replay_says_when_training_made_fewer_transitions(made):
    log = run_main("--kind", "medium-replay", "--transitions", 10_000, "--out", made["dir"] / "c" / "replay.hdf5",
                   "--policy-dir", made["pol"])
    data, attrs = load(made["dir"] / "c" / "replay.hdf5")
    assert attrs["transitions"] == int(attrs["policy_checkpoint_step"][0]) < 10_000
    assert "fewer than --transitions 10000" in log
    assert data["terminals"][-1] or data["timeouts"][-1]
