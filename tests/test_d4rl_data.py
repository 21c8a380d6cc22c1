"""D4RLDataModule on tiny HDF5 files written here: episode cuts, penalties, returns, padding, normalization,
the split, batches, malformed files, env ids, metadata and the Minari path (with a fake ``minari``)."""

from __future__ import annotations

import json
import math
import re
import sys
import types

import h5py
import numpy as np
import pytest
import torch

from datamodules.d4rl import (
    D4RL_REF_SCORES,
    D4RLDataModule,
    env_family,
    normalized_score,
    split_episodes,
)


def write_h5(path, attrs=None, **arrays):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    return str(path)


def two_episode_arrays():
    """Episode 0: 3 steps ending in a terminal, rewards 1 2 3; episode 1: 4 steps ending in a timeout, rewards 1."""
    n = 7
    obs = np.stack([np.arange(n, dtype=np.float32), 10.0 + 3.0 * np.arange(n, dtype=np.float32) ** 2], axis=1)
    return dict(
        observations=obs,
        actions=np.arange(n, dtype=np.float32)[:, None] + 0.5,
        rewards=np.array([1, 2, 3, 1, 1, 1, 1], dtype=np.float32),
        terminals=np.array([0, 0, 1, 0, 0, 0, 0], dtype=bool),
        timeouts=np.array([0, 0, 0, 0, 0, 0, 1], dtype=bool),
        next_observations=obs + 1,  # ignored
    )


@pytest.fixture
def two_ep(tmp_path):
    return write_h5(tmp_path / "hopper-tiny.hdf5", **two_episode_arrays())


def make(path, **kw):
    kw = {"horizon": 2, "batch_size": 2, "discount": 0.5, "termination_penalty": -10.0, "reward_scale": 2.0,
          "val_fraction": 0.0, **kw}
    dm = D4RLDataModule(path, **kw)
    dm.setup("fit")
    return dm


def window(ds, episode, step):
    i = [j for j in range(len(ds)) if int(ds.episodes[j]) == episode and int(ds.steps[j]) == step]
    assert len(i) == 1
    return ds[i[0]]


@pytest.mark.parametrize("terminals,timeouts,lengths,terminal,timeout", [
    ([0, 0, 1, 0, 0, 0, 1], [0] * 7, [3, 4], [1, 1], [0, 0]),
    ([0, 0, 1, 0, 0], [0, 0, 0, 0, 1], [3, 2], [1, 0], [0, 1]),
    ([0, 1, 0, 0], [0, 0, 0, 0], [2, 2], [1, 0], [0, 0]),  # trailing run cut by the file's end
    ([0, 0, 0], [0, 0, 0], [3], [0], [0]),
    ([1, 0], [1, 1], [1, 1], [1, 0], [0, 1]),  # both flags: a terminal
])
def test_split_episodes(terminals, timeouts, lengths, terminal, timeout):
    got = split_episodes(np.array(terminals), np.array(timeouts))
    assert got[0].tolist() == lengths
    assert got[1].tolist() == [bool(v) for v in terminal]
    assert got[2].tolist() == [bool(v) for v in timeout]


# discount 0.5, penalty -10 on the terminal step of episode 0 only: rewards [1, 2, -7] and [1, 1, 1, 1]
TO_GO = {(0, 0): 1 + 0.5 * 2 + 0.25 * -7, (0, 1): 2 + 0.5 * -7, (0, 2): -7.0,
         (1, 0): 1 + 0.5 + 0.25 + 0.125, (1, 1): 1 + 0.5 + 0.25, (1, 2): 1.5, (1, 3): 1.0}
WINDOW_H2 = {(0, 0): 1 + 0.5 * 2, (0, 1): 2 + 0.5 * -7, (0, 2): -7.0,
             (1, 0): 1.5, (1, 1): 1.5, (1, 2): 1.5, (1, 3): 1.0 + 0.5 * 0}


@pytest.mark.parametrize("returns,expected", [("to_go", TO_GO), ("window", WINDOW_H2)])
def test_returns_by_hand(two_ep, returns, expected):
    dm = make(two_ep, returns=returns)
    assert len(dm.train_set) == 7 and len(dm.val_set) == 0  # a window per step 0..L-1 of each episode
    for (e, t), r in expected.items():
        assert window(dm.train_set, e, t)["cond"].item() == pytest.approx(r / 2.0, abs=1e-6), (e, t)


def test_window_return_differs_from_to_go_on_long_episodes(two_ep):
    to_go, win = make(two_ep, horizon=3), make(two_ep, horizon=3, returns="window")
    # episode 1 from step 0: to go 1.875, window of 3 steps 1.75
    assert window(to_go.train_set, 1, 0)["cond"].item() * 2 == pytest.approx(1.875)
    assert window(win.train_set, 1, 0)["cond"].item() * 2 == pytest.approx(1.75)


def test_termination_penalty_only_on_terminal_step(two_ep):
    a, b = make(two_ep, termination_penalty=0.0), make(two_ep)
    for e, t in TO_GO:
        diff = (window(b.train_set, e, t)["cond"].item() - window(a.train_set, e, t)["cond"].item()) * 2
        expected = -10.0 * 0.5 ** (2 - t) if e == 0 else 0.0  # the penalty sits on step 2 of episode 0
        assert diff == pytest.approx(expected, abs=1e-6), (e, t)


def test_padding_mask_and_normalization(two_ep):
    dm = make(two_ep)
    obs = two_episode_arrays()["observations"].astype(np.float64)
    mean, std = obs.mean(0), obs.std(0)
    assert dm.state_mean.dtype == torch.float32 and dm.state_mean.shape == (2,)
    np.testing.assert_allclose(dm.state_mean.numpy(), mean, rtol=1e-6)
    np.testing.assert_allclose(dm.state_std.numpy(), std, rtol=1e-6)
    w = window(dm.train_set, 0, 2)  # the last step of episode 0, then one padding step
    assert w["mask"].tolist() == [True, False]
    np.testing.assert_allclose(w["x"][0].numpy(), (obs[2] - mean) / std, rtol=1e-5)
    np.testing.assert_allclose(w["x"][1].numpy(), (0 - mean) / std, rtol=1e-5)  # raw zero, normalized
    assert w["actions"].tolist() == [[2.5], [0.0]]
    w = window(dm.train_set, 1, 1)  # inside episode 1: rows 4, 5 of the file
    assert w["mask"].tolist() == [True, True]
    np.testing.assert_allclose(w["x"].numpy(), (obs[4:6] - mean) / std, rtol=1e-5)
    assert w["actions"].tolist() == [[4.5], [5.5]]
    x = torch.tensor(obs[:3], dtype=torch.float32)
    torch.testing.assert_close(dm.unnormalize_states(dm.normalize_states(x)), x)


def test_std_floor(tmp_path):
    a = two_episode_arrays()
    a["observations"][:, 1] = 5.0
    dm = make(write_h5(tmp_path / "hopper.hdf5", **a))
    assert dm.state_std[1].item() == pytest.approx(1e-6)


def many_episodes(tmp_path, num=20, length=3, name="walker2d-many.hdf5", **attrs):
    n = num * length
    rng = np.random.default_rng(0)
    term = np.zeros(n, bool)
    term[length - 1::length] = True
    return write_h5(tmp_path / name, attrs=attrs, observations=rng.normal(size=(n, 3)).astype(np.float32),
                    actions=rng.normal(size=(n, 2)).astype(np.float32), rewards=rng.normal(size=n),
                    terminals=term, timeouts=np.zeros(n, bool)), length


def test_split_and_train_statistics(tmp_path):
    path, length = many_episodes(tmp_path)
    dm = make(path, val_fraction=0.1, seed=3)
    tr, va = dm.train_episodes, dm.val_episodes
    assert len(va) == 2 and len(tr) == 18 and not set(tr) & set(va) and sorted(tr + va) == list(range(20))
    assert set(dm.val_set.episodes.tolist()) == set(va) and set(dm.train_set.episodes.tolist()) == set(tr)
    assert make(path, val_fraction=0.1, seed=3).val_episodes == va
    assert any(make(path, val_fraction=0.1, seed=s).val_episodes != va for s in range(4, 8))
    with h5py.File(path) as f:
        obs = f["observations"][()].astype(np.float64)
    rows = np.concatenate([np.arange(e * length, (e + 1) * length) for e in tr])
    np.testing.assert_allclose(dm.state_mean.numpy(), obs[rows].mean(0), rtol=1e-5)
    np.testing.assert_allclose(dm.state_std.numpy(), obs[rows].std(0), rtol=1e-5)
    assert not np.allclose(dm.state_mean.numpy(), obs.mean(0))  # val episodes are not in the statistics
    m = dm.metadata()
    assert (m["num_episodes"], m["num_train_episodes"], m["num_val_episodes"], m["num_transitions"]) == (20, 18, 2, 60)


def test_batches_through_dataloader(tmp_path):
    path, _ = many_episodes(tmp_path)
    dm = make(path, horizon=4, batch_size=8, val_fraction=0.1)
    batch = next(iter(dm.train_dataloader()))
    assert set(batch) == {"x", "cond", "actions", "mask"}
    assert batch["x"].shape == (8, 4, 3) and batch["x"].dtype == torch.float32
    assert batch["cond"].shape == (8, 1) and batch["cond"].dtype == torch.float32
    assert batch["actions"].shape == (8, 4, 2) and batch["actions"].dtype == torch.float32
    assert batch["mask"].shape == (8, 4) and batch["mask"].dtype == torch.bool
    assert batch["mask"][:, 0].all() and not batch["mask"][:, 3].any()  # episodes of 3 steps, windows of 4
    assert (batch["actions"][~batch["mask"]] == 0).all()
    assert len(dm.train_dataloader()) == 18 * 3 // 8  # drop_last
    again = next(iter(make(path, horizon=4, batch_size=8, val_fraction=0.1).train_dataloader()))
    torch.testing.assert_close(again["x"], batch["x"])  # shuffling seeded from seed
    val = list(dm.val_dataloader())
    assert sum(len(b["x"]) for b in val) == 6
    assert sorted(float(x) for b in val for x in b["x"][:, 0, 0]) == sorted(
        float(dm.val_set[i]["x"][0, 0]) for i in range(len(dm.val_set)))  # every window once, in a fixed order


def test_setup_reads_once(two_ep):
    dm = D4RLDataModule(two_ep, horizon=2, val_fraction=0.0)
    calls = []
    read = dm.read
    dm.read = lambda: calls.append(1) or read()
    for stage in ("fit", "validate", "test"):
        dm.setup(stage)
    assert len(calls) == 1


def test_trailing_cut_episode_and_dataset_return(tmp_path):
    a = two_episode_arrays()
    a["timeouts"][6] = False  # episode 1 now ends at the file's end: not complete, not terminal
    a["terminals"][4] = True  # ... and episode 1 is rows 3-4 (return 2), rows 5-6 trail (return 2)
    a["rewards"][5:] = 7.0
    dm = make(write_h5(tmp_path / "hopper.hdf5", **a), termination_penalty=0.0)
    m = dm.metadata()
    assert m["num_episodes"] == 3 and m["num_complete_episodes"] == 2 and m["num_terminal_episodes"] == 2
    assert dm.dataset_return == pytest.approx((6 + 2) / 2)  # raw returns of the complete episodes
    assert m["dataset_return_all_episodes"] == pytest.approx((6 + 2 + 14) / 3)
    assert dm.dataset_normalized_return == pytest.approx(normalized_score("Hopper-v5", 4.0))


def test_single_episode_all_train_with_warning(tmp_path):
    a = {k: v[:3] for k, v in two_episode_arrays().items()}
    with pytest.warns(UserWarning, match="single episode"):
        dm = make(write_h5(tmp_path / "hopper.hdf5", **a), val_fraction=0.1)
    assert len(dm.train_set) == 3 and len(dm.val_set) == 0 and list(dm.val_dataloader()) == []


def test_episode_longer_than_max_path_length(two_ep):
    with pytest.raises(ValueError, match="max_path_length=3"):
        make(two_ep, max_path_length=3)
    assert make(two_ep, max_path_length=4).metadata()["num_episodes"] == 2


def test_too_few_windows_for_a_batch(two_ep):
    with pytest.raises(ValueError, match="batch_size"):
        make(two_ep, batch_size=8).train_dataloader()


@pytest.mark.parametrize("kw,option", [
    ({"horizon": 1}, "horizon"), ({"val_fraction": 1.0}, "val_fraction"), ({"val_fraction": -0.1}, "val_fraction"),
    ({"discount": 0.0}, "discount"), ({"discount": 1.01}, "discount"), ({"returns": "total"}, "returns"),
    ({"reward_scale": 0.0}, "reward_scale"), ({"max_path_length": 0}, "max_path_length"),
    ({"batch_size": 0}, "batch_size"),
])
def test_option_validation(kw, option):
    with pytest.raises(ValueError, match=option):
        D4RLDataModule("unused.hdf5", **kw)


# ---------------------------------------------------------------- malformed files
def _missing_rewards(a):
    del a["rewards"]


def _short_rewards(a):
    a["rewards"] = a["rewards"][:6]


def _nan_obs(a):
    a["observations"][4, 1] = np.nan


def _inf_actions(a):
    a["actions"][5, 0] = np.inf


def _empty(a):
    for k in list(a):
        a[k] = a[k][:0]


@pytest.mark.parametrize("corrupt,exc,pattern", [
    (_missing_rewards, KeyError, r"missing dataset 'rewards' \(a D4RL file needs observations, actions, rewards, "
                                 r"terminals, timeouts\)"),
    (_short_rewards, ValueError, r"'rewards' has 6 rows but 'observations' has 7"),
    (_nan_obs, ValueError, r"'observations' has a non-finite value .* at row 4"),
    (_inf_actions, ValueError, r"'actions' has a non-finite value .* at row 5"),
    (_empty, ValueError, r"empty dataset \(0 transitions\)"),
])
def test_malformed_file(tmp_path, corrupt, exc, pattern):
    a = two_episode_arrays()
    corrupt(a)
    path = write_h5(tmp_path / "hopper.hdf5", **a)
    with pytest.raises(exc, match=re.escape(path) + ": .*" + pattern):
        make(path)


def test_not_hdf5(tmp_path):
    path = tmp_path / "hopper.hdf5"
    path.write_text("not hdf5 at all")
    with pytest.raises(OSError, match=re.escape(str(path)) + ": not an HDF5 file"):
        make(str(path))


def test_missing_file(tmp_path):
    path = str(tmp_path / "hopper-nope.hdf5")
    with pytest.raises(FileNotFoundError, match=re.escape(path)):
        make(path)


# ---------------------------------------------------------------- env ids, scales, scores
@pytest.mark.parametrize("env_id,family", [("Hopper-v5", "hopper"), ("HalfCheetah-v4", "halfcheetah"),
                                           ("Walker2d-v5", "walker2d"), ("Ant", "ant")])
def test_env_family(env_id, family):
    assert env_family(env_id) == family


@pytest.mark.parametrize("name,attrs,kw,env_id,scale", [
    ("data.hdf5", {"env_id": "Walker2d-v5"}, {}, "Walker2d-v5", 550.0),
    ("halfcheetah-medium-v2.hdf5", {}, {}, "HalfCheetah-v5", 1200.0),
    ("hopper_medium_replay.hdf5", {}, {}, "Hopper-v5", 400.0),
    ("walker2d.hdf5", {"env_id": "Hopper-v4"}, {}, "Hopper-v4", 400.0),  # the attr beats the name
    ("hopper.hdf5", {"env_id": "Hopper-v4"}, {"env_id": "Walker2d-v3"}, "Walker2d-v3", 550.0),  # the option wins
    ("hopper.hdf5", {}, {"reward_scale": 7.0}, "Hopper-v5", 7.0),
    ("ant.hdf5", {}, {"env_id": "Ant-v5", "reward_scale": 3.0}, "Ant-v5", 3.0),
])
def test_env_id_and_reward_scale(tmp_path, name, attrs, kw, env_id, scale):
    dm = D4RLDataModule(write_h5(tmp_path / name, attrs=attrs, **two_episode_arrays()), horizon=2, val_fraction=0, **kw)
    dm.setup()
    assert (dm.env_id, dm.reward_scale) == (env_id, scale)
    if env_family(env_id) not in D4RL_REF_SCORES:
        assert math.isnan(dm.dataset_normalized_return) and dm.metadata()["ref_scores"] == {}


def test_env_id_and_reward_scale_errors(tmp_path):
    path = write_h5(tmp_path / "data.hdf5", **two_episode_arrays())
    with pytest.raises(ValueError, match="env_id"):
        make(path, reward_scale=None)
    with pytest.raises(ValueError, match="reward_scale"):
        make(path, env_id="Ant-v5", reward_scale=None)


def test_normalized_score():
    lo, hi = D4RL_REF_SCORES["hopper"]
    assert normalized_score("Hopper-v5", lo) == pytest.approx(0.0)
    assert normalized_score("hopper-v2", hi) == pytest.approx(1.0)
    assert normalized_score("Ant-v5", 3.0) != normalized_score("Ant-v5", 3.0)  # NaN
    assert normalized_score("Ant-v5", 5.0, ref_scores=(0.0, 10.0)) == pytest.approx(0.5)
    np.testing.assert_allclose(normalized_score("Hopper-v5", np.array([lo, hi])), [0.0, 1.0])


# ---------------------------------------------------------------- metadata
def test_metadata_round_trip(tmp_path):
    attrs = {"env_id": "Hopper-v5", "kind": "medium", "seed": 7, "policy_return": 1234.5}
    path, _ = many_episodes(tmp_path, name="data.hdf5", **attrs)
    dm = make(path, val_fraction=0.1, reward_scale=None)
    m = dm.metadata()
    json.dumps(m)
    for k in ("obs_dim", "act_dim", "env_id", "reward_scale", "horizon", "discount", "returns", "state_mean",
              "state_std", "dataset_return", "dataset_normalized_return", "source", "kind", "seed", "num_episodes",
              "num_train_episodes", "num_val_episodes", "num_transitions", "ref_scores"):
        assert k in m, k
    assert (m["obs_dim"], m["act_dim"], m["env_id"], m["reward_scale"], m["kind"], m["seed"]) == \
        (3, 2, "Hopper-v5", 400.0, "medium", 7)
    assert m["source"] == path and m["ref_scores"] == {"d4rl": list(D4RL_REF_SCORES["hopper"])}
    assert m["file_attrs"]["policy_return"] == 1234.5
    assert m["state_mean"] == pytest.approx(dm.state_mean.tolist())

    fresh = D4RLDataModule(path)
    fresh.load_state_dict(json.loads(json.dumps(dm.state_dict())))
    assert fresh.metadata() == m
    assert fresh.obs_dim == 3 and fresh.env_id == "Hopper-v5" and fresh.horizon == 2
    torch.testing.assert_close(fresh.state_std, dm.state_std)
    assert fresh.state_mean.dtype == torch.float32

    dm.load_state_dict(m)  # after setup: consistent, nothing changes
    with pytest.raises(ValueError, match="obs_dim"):
        dm.load_state_dict({**m, "obs_dim": 5})
    with pytest.warns(UserWarning, match="state_mean"):
        dm.load_state_dict({**m, "state_mean": [9.0, 9.0, 9.0]})
    assert D4RLDataModule(path).state_dict() == {}


def test_hparams_are_plain(two_ep):
    dm = D4RLDataModule(two_ep, horizon=8)
    assert dm.hparams["horizon"] == 8 and dm.hparams["path"] == two_ep and dm.hparams["env_id"] is None


# ---------------------------------------------------------------- Minari
def fake_minari(episodes, metadata):
    loaded = []

    def load_dataset(dataset_id):
        loaded.append(dataset_id)
        return types.SimpleNamespace(iterate_episodes=lambda: iter(episodes),
                                     storage=types.SimpleNamespace(metadata=metadata))

    return types.SimpleNamespace(load_dataset=load_dataset, loaded=loaded)


def minari_episode(i, t, terminated, truncated):
    obs = np.stack([np.arange(t + 1), np.full(t + 1, float(i))], axis=1).astype(np.float64)
    term, trunc = np.zeros(t, bool), np.zeros(t, bool)
    term[-1], trunc[-1] = terminated, truncated
    return types.SimpleNamespace(id=i, observations=obs, actions=np.ones((t, 1)), rewards=np.ones(t),
                                 terminations=term, truncations=trunc)


@pytest.mark.parametrize("metadata,ref", [({"ref_min_score": -1.0, "ref_max_score": 9.0}, (-1.0, 9.0)), ({}, None)])
def test_minari(monkeypatch, metadata, ref):
    eps = [minari_episode(0, 3, True, False), minari_episode(1, 2, False, True), minari_episode(2, 2, False, False)]
    fake = fake_minari(eps, metadata)
    monkeypatch.setitem(sys.modules, "minari", fake)
    dm = make("minari:mujoco/hopper/medium-v0", reward_scale=None, termination_penalty=0.0)
    assert fake.loaded == ["mujoco/hopper/medium-v0"]
    assert dm.env_id == "Hopper-v5" and dm.reward_scale == 400.0 and dm.minari_ref_scores == ref
    m = dm.metadata()
    assert m["num_episodes"] == 3 and m["num_transitions"] == 7 and m["num_complete_episodes"] == 2
    assert m["ref_scores"].get("minari") == (None if ref is None else list(ref))
    assert m["source"] == "minari:mujoco/hopper/medium-v0"
    # the final observation of each episode is dropped; episodes stay apart even without a flag
    obs = np.concatenate([e.observations[:-1] for e in eps])
    np.testing.assert_allclose(dm.state_mean.numpy(), obs.mean(0), rtol=1e-6)
    assert window(dm.train_set, 0, 2)["mask"].tolist() == [True, False]
    assert window(dm.train_set, 2, 0)["cond"].item() * 400 == pytest.approx(1.5)  # 1 + 0.5 * 1
    assert dm.dataset_return == pytest.approx((3 + 2) / 2)


def test_minari_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(ImportError, match="pip install minari"):
        make("minari:mujoco/hopper/medium-v0")


def test_budget_cut_episode_is_not_complete(tmp_path):
    """tools/make_d4rl_dataset.py flags the episode its transition budget cut (infos/cut): not complete."""
    a = two_episode_arrays()
    cut = np.zeros(7, dtype=bool)
    cut[-1] = True
    path = tmp_path / "hopper-cut.hdf5"
    write_h5(path, **a)
    with h5py.File(path, "a") as f:
        f.create_dataset("infos/cut", data=cut)
    dm = make(str(path))
    assert dm.dataset_return == pytest.approx(6.0)  # only episode 0 (1 + 2 + 3) is complete
    assert make(write_h5(tmp_path / "hopper-nocut.hdf5", **a)).dataset_return == pytest.approx(5.0)


def test_validation_order_is_fixed_and_mixed(tmp_path):
    dm = make(many_episodes(tmp_path, num=40, length=3)[0], val_fraction=0.5, batch_size=4)
    order1 = [float(e) for b in dm.val_dataloader() for e in b["x"][:, 0, 0]]
    order2 = [float(e) for b in dm.val_dataloader() for e in b["x"][:, 0, 0]]
    natural = [float(dm.val_set[i]["x"][0, 0]) for i in range(len(dm.val_set))]
    assert order1 == order2 and order1 != natural and sorted(order1) == sorted(natural)
