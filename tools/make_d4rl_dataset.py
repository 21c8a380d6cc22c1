"""Make a D4RL-style offline RL dataset (HDF5, D4RL's layout) from a PPO behaviour policy trained here.

    python tools/make_d4rl_dataset.py --env Hopper-v5 --kind medium --seed 0 --out data/d4rl/hopper-medium-s0.hdf5

No D4RL file can be downloaded on these machines, so this makes one: it trains stable-baselines3 PPO
(MlpPolicy, default hyper-parameters, CPU, seed S) on a gymnasium MuJoCo env for --ppo-steps steps,
saving a checkpoint every ppo_steps/10 steps plus the final policy, and records every transition PPO's
rollouts made. The checkpoints and the recorded transitions are cached in --policy-dir (default:
OUT's directory / policies_{env}_{seed}_{ppo_steps}, with a manifest.json of checkpoint steps and
evaluated returns), so the next kind for the same env/seed/ppo-steps reuses them instead of retraining.

Each checkpoint is scored by its mean return over --eval-episodes deterministic episodes (fixed env
seeds). The final policy is the last checkpoint; the medium policy is the checkpoint whose return is
closest to one third of the final's. The kinds map to D4RL's:

* ``medium``: stochastic rollouts of the medium policy (D4RL: a policy at about 1/3 of expert);
* ``medium-replay``: every transition of PPO's training rollouts up to (and including) the medium
  checkpoint's step, in order (D4RL: the replay buffer of the run until it reached medium level);
* ``expert``: stochastic rollouts of the final policy;
* ``medium-expert``: the medium rollouts and the expert rollouts concatenated, half the transitions each.

Rollouts use ``deterministic=False`` (D4RL's behaviour data comes from stochastic policies) with env and
torch seeds derived from S, so a file is a function of its arguments. Exactly --transitions transitions
are written (medium-replay: at most that many, the first ones of training). Datasets: observations,
next_observations, actions (float32), rewards (float32), terminals (true env termination), timeouts (the
1000-step time limit, and also the last transition of an episode cut short by the transition budget,
so every episode ends in terminals | timeouts), infos/qpos, infos/qvel. Normalized scores use D4RL's
reference returns (hopper, walker2d, halfcheetah; NaN for other envs).

Note: gymnasium's v5 MuJoCo envs are not D4RL's v2 (gym 0.x / mujoco-py) envs. With default options the
observations are the same (11 dims for hopper, 17 for walker2d and halfcheetah), but the dynamics and
contact parameters differ a bit, so returns and normalized scores are comparable to D4RL's only roughly.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

KINDS = ("medium", "medium-replay", "expert", "medium-expert")
# D4RL's reference returns (d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE, the v2 locomotion envs)
REF_SCORES = {"hopper": (-20.272305, 3234.3), "walker2d": (1.629008, 4592.3), "halfcheetah": (-280.178953, 12135.0)}
EVAL_SEED0 = 10_000  # evaluation episode i resets with seed EVAL_SEED0 + i, the same for every checkpoint
ROLLOUT_TAGS = {"medium": 1, "expert": 2}  # the medium half of medium-expert equals the start of medium
MANIFEST = "manifest.json"
TRANSITIONS_FILE = "training_transitions.npz"
KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def fail(msg: str):
    sys.exit(f"make_d4rl_dataset: {msg}")


def family(env_id: str) -> str:
    """'Hopper-v5' -> 'hopper'; 'ALE/Pong-v5' -> 'ale/pong'."""
    return env_id.lower().split("-v")[0]


def normalize(env_id: str, ret: float) -> float:
    """D4RL-normalized return (R - ref_min) / (ref_max - ref_min); NaN for envs without reference scores."""
    if family(env_id) not in REF_SCORES:
        return float("nan")
    lo, hi = REF_SCORES[family(env_id)]
    return (float(ret) - lo) / (hi - lo)


def make_env(env_id: str):
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        fail(f"--env {env_id!r}: gymnasium cannot make it ({type(e).__name__}: {e})")
    if not isinstance(env.action_space, gym.spaces.Box) or not isinstance(env.observation_space, gym.spaces.Box):
        fail(f"--env {env_id!r}: needs Box observation and action spaces (a MuJoCo env), "
             f"got {env.observation_space} / {env.action_space}")
    return env


def physics_state(env):
    """(qpos, qvel) of a MuJoCo env, or None."""
    data = getattr(env.unwrapped, "data", None)
    if data is None or not hasattr(data, "qpos"):
        return None
    return np.array(data.qpos, dtype=np.float32), np.array(data.qvel, dtype=np.float32)


class Buffer:
    """Transitions in order; ``cut`` marks the last transition of an episode ended by the budget."""

    def __init__(self):
        self.cols = {k: [] for k in (*KEYS, "cut", "qpos", "qvel")}

    def __len__(self):
        return len(self.cols["rewards"])

    def add(self, obs, action, reward, next_obs, terminated, truncated, state):
        c = self.cols
        c["observations"].append(np.asarray(obs, dtype=np.float32))
        c["actions"].append(np.asarray(action, dtype=np.float32).reshape(-1))
        c["rewards"].append(np.float32(reward))
        c["next_observations"].append(np.asarray(next_obs, dtype=np.float32))
        c["terminals"].append(bool(terminated))
        c["timeouts"].append(bool(truncated))
        c["cut"].append(False)
        if state is not None:
            c["qpos"].append(state[0])
            c["qvel"].append(state[1])

    def arrays(self) -> dict:
        c = self.cols
        out = {k: np.stack(c[k]) for k in ("observations", "actions", "next_observations")}
        out["rewards"] = np.asarray(c["rewards"], dtype=np.float32)
        for k in ("terminals", "timeouts", "cut"):
            out[k] = np.asarray(c[k], dtype=bool)
        if c["qpos"] and len(c["qpos"]) == len(self):
            out["qpos"], out["qvel"] = np.stack(c["qpos"]), np.stack(c["qvel"])
        return out


def cut_at(data: dict, n: int) -> dict:
    """The first n transitions; an episode left open at the end gets timeouts = cut = True."""
    out = {k: v[:n].copy() for k, v in data.items()}
    if n and not (out["terminals"][-1] or out["timeouts"][-1]):
        out["timeouts"][-1] = out["cut"][-1] = True
    return out


def concat(parts: list[dict]) -> dict:
    keys = set.intersection(*(set(p) for p in parts))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k in keys}


def _recorder_class():
    import gymnasium as gym

    class TransitionRecorder(gym.Wrapper):
        """Logs every step of the wrapped env: obs, the action actually passed to step (after SB3's
        clipping), reward, next obs, terminated, truncated and the MuJoCo state at obs."""

        def __init__(self, env):
            super().__init__(env)
            self.buffer = Buffer()
            self._obs = self._state = None

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            self._obs, self._state = obs, physics_state(self.env)
            return obs, info

        def step(self, action):
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            self.buffer.add(self._obs, action, reward, next_obs, terminated, truncated, self._state)
            self._obs, self._state = next_obs, physics_state(self.env)
            return next_obs, reward, terminated, truncated, info

    return TransitionRecorder


def _callbacks(ppo_steps: int, policy_dir: Path, progress: bool):
    from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback

    class Checkpoints(BaseCallback):
        """Saves the acting policy at every multiple of ``every`` steps up to ppo_steps, and the final one."""

        def __init__(self):
            super().__init__()
            self.every, self.saved = max(1, ppo_steps // 10), []

        def _save(self):
            name = f"ckpt_{self.num_timesteps:09d}.zip"
            self.model.save(policy_dir / name)
            self.saved.append({"step": int(self.num_timesteps), "file": name})

        def _on_step(self):
            if self.num_timesteps % self.every == 0 and self.num_timesteps <= ppo_steps:
                self._save()
            return True

        def _on_training_end(self):
            if not self.saved or self.saved[-1]["step"] != self.num_timesteps:
                self._save()

    class Tqdm(BaseCallback):
        def _on_training_start(self):
            from tqdm import tqdm

            total, n = self.locals["total_timesteps"], getattr(self.model, "n_steps", 1) * self.training_env.num_envs
            self.pbar = tqdm(total=-(-total // n) * n, desc="PPO", unit="step", mininterval=1.0)  # whole rollouts

        def _on_step(self):
            self.pbar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self):
            self.pbar.close()

    ckpt = Checkpoints()
    if not progress:
        return ckpt, [ckpt]
    has_rich = importlib.util.find_spec("rich") is not None and importlib.util.find_spec("tqdm") is not None
    return ckpt, [ckpt, ProgressBarCallback() if has_rich else Tqdm()]


def train(env_id: str, seed: int, ppo_steps: int, policy_dir: Path, progress: bool = True) -> dict:
    """Train PPO, save the checkpoints and the recorded training transitions, write and return the manifest."""
    from stable_baselines3 import PPO

    policy_dir.mkdir(parents=True, exist_ok=True)
    (policy_dir / MANIFEST).unlink(missing_ok=True)
    env = _recorder_class()(make_env(env_id))
    model = PPO("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    ckpt, callbacks = _callbacks(ppo_steps, policy_dir, progress)
    t0 = time.time()
    model.learn(total_timesteps=ppo_steps, callback=callbacks)
    wall = time.time() - t0
    data = env.buffer.arrays()
    tmp = policy_dir / f"{TRANSITIONS_FILE}.tmp.npz"
    np.savez(tmp, **data)
    os.replace(tmp, policy_dir / TRANSITIONS_FILE)
    manifest = {"env_id": env_id, "seed": seed, "ppo_steps": ppo_steps, "steps_trained": int(model.num_timesteps),
                "ppo_wall_s": round(wall, 1), "steps_per_s": round(model.num_timesteps / wall, 1),
                "checkpoints": ckpt.saved, "training_transitions": TRANSITIONS_FILE,
                "episodes_recorded": int((data["terminals"] | data["timeouts"]).sum()), "evaluations": {},
                "versions": versions()}
    write_manifest(policy_dir, manifest)
    print(f"trained PPO on {env_id} for {model.num_timesteps} steps in {wall:.1f} s "
          f"({model.num_timesteps / wall:.0f} steps/s); policies in {policy_dir}", flush=True)
    return manifest


def write_manifest(policy_dir: Path, manifest: dict) -> None:
    tmp = policy_dir / f"{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, policy_dir / MANIFEST)


def load_or_train(env_id: str, seed: int, ppo_steps: int, policy_dir: Path, progress: bool = True) -> dict:
    path = policy_dir / MANIFEST
    if path.is_file():
        m = json.loads(path.read_text())
        if (m.get("env_id"), m.get("seed"), m.get("ppo_steps")) != (env_id, seed, ppo_steps):
            fail(f"--policy-dir {policy_dir} holds policies for env {m.get('env_id')}, seed {m.get('seed')}, "
                 f"ppo-steps {m.get('ppo_steps')}, not {env_id}/{seed}/{ppo_steps}; choose another --policy-dir")
        files = [c["file"] for c in m["checkpoints"]] + [m["training_transitions"]]
        if all((policy_dir / f).is_file() for f in files):
            print(f"reusing trained policies from {policy_dir} (trained {m['steps_trained']} steps "
                  f"in {m['ppo_wall_s']} s)", flush=True)
            return m
    return train(env_id, seed, ppo_steps, policy_dir, progress)


def load_policy(policy_dir: Path, ckpt: dict):
    from stable_baselines3 import PPO

    return PPO.load(policy_dir / ckpt["file"], device="cpu")


def evaluate(model, env_id: str, episodes: int) -> float:
    """Mean return over deterministic episodes with env seeds EVAL_SEED0 + i."""
    env, returns = make_env(env_id), []
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED0 + i)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def evaluate_checkpoints(manifest: dict, policy_dir: Path, episodes: int) -> list[float]:
    """Each checkpoint's evaluated mean return (cached in the manifest per number of episodes)."""
    key = str(episodes)
    cached = manifest.setdefault("evaluations", {}).get(key)
    if cached and len(cached) == len(manifest["checkpoints"]):
        return [float(r) for r in cached]
    returns = [evaluate(load_policy(policy_dir, c), manifest["env_id"], episodes) for c in manifest["checkpoints"]]
    manifest["evaluations"][key] = returns
    manifest["eval_seeds"] = f"{EVAL_SEED0} + i, deterministic=True"
    write_manifest(policy_dir, manifest)
    return returns


def choose_medium(returns: list[float]) -> int:
    """Index of the checkpoint whose return is closest to a third of the last (final) one's; ties: earliest."""
    target = returns[-1] / 3.0
    return int(min(range(len(returns)), key=lambda i: (abs(returns[i] - target), i)))


def rollout(model, env_id: str, n: int, seed: int, tag: str, progress: bool = True) -> dict:
    """n transitions of stochastic rollouts; env reset seeds and torch's sampling seed derive from (seed, tag)."""
    import torch
    from tqdm import tqdm

    rng = np.random.default_rng([seed, ROLLOUT_TAGS[tag]])
    torch.manual_seed(int(rng.integers(2**31 - 1)))
    env, buf = make_env(env_id), Buffer()
    pbar = tqdm(total=n, desc=f"rollout {tag}", unit="step", mininterval=1.0, disable=not progress)
    while len(buf) < n:
        obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
        while True:
            state = physics_state(env)
            action, _ = model.predict(obs, deterministic=False)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buf.add(obs, action, reward, next_obs, terminated, truncated, state)
            pbar.update(1)
            if terminated or truncated or len(buf) == n:
                break
            obs = next_obs
    pbar.close()
    env.close()
    return cut_at(buf.arrays(), n)


def replay(policy_dir: Path, manifest: dict, step: int, n: int) -> dict:
    """PPO's training transitions before checkpoint ``step`` (the ones made up to it), at most n of them."""
    with np.load(policy_dir / manifest["training_transitions"]) as f:
        data = {k: f[k] for k in f.files}
    return cut_at(data, min(n, step, len(data["rewards"])))


def episode_returns(data: dict) -> tuple[list[float], int]:
    """(returns of complete episodes, number of episodes including ones cut by the budget)."""
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    starts = np.concatenate([[0], ends[:-1] + 1])
    rets = [float(data["rewards"][s:e + 1].sum()) for s, e in zip(starts, ends) if not data["cut"][e]]
    return rets, len(ends)


def versions() -> dict:
    def v(pkg):
        try:
            return importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            return "n/a"

    return {"gymnasium_version": v("gymnasium"), "mujoco_version": v("mujoco"), "sb3_version": v("stable-baselines3")}


def write_hdf5(path: Path, data: dict, attrs: dict) -> None:
    """D4RL layout; written to a temporary file next to ``path`` and renamed, so a kill leaves no half file."""
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as f:
            for k in KEYS:
                f.create_dataset(k, data=data[k])
            f.create_dataset("infos/cut", data=data["cut"])  # the episode the transition budget cut short
            if "qpos" in data:
                f.create_dataset("infos/qpos", data=data["qpos"])
                f.create_dataset("infos/qvel", data=data["qvel"])
            for k, v in attrs.items():
                f.attrs[k] = v
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _nan_to_none(x):
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return None if isinstance(x, float) and math.isnan(x) else x


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", required=True, help="gymnasium env id, e.g. Hopper-v5, Walker2d-v5, HalfCheetah-v5")
    p.add_argument("--kind", required=True, help="|".join(KINDS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output .hdf5 file")
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--ppo-steps", type=int, default=200_000)
    p.add_argument("--policy-dir", default=None, help="default: OUT's dir / policies_{env}_{seed}_{ppo_steps}")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a = p.parse_args(argv)
    if a.kind not in KINDS:
        p.error(f"--kind {a.kind!r} is not one of {', '.join(KINDS)}")
    for opt in ("transitions", "ppo_steps", "eval_episodes"):
        if getattr(a, opt) <= 0:
            p.error(f"--{opt.replace('_', '-')} must be positive, got {getattr(a, opt)}")
    if a.seed < 0:
        p.error(f"--seed must be >= 0, got {a.seed}")
    return a


def main(argv=None) -> dict:
    a = parse_args(argv)
    import torch

    torch.set_num_threads(1)
    out = Path(a.out)
    make_env(a.env).close()  # a clear error for an unknown env before anything else
    policy_dir = Path(a.policy_dir) if a.policy_dir else out.parent / f"policies_{a.env.replace('/', '_')}_{a.seed}_{a.ppo_steps}"
    progress = not a.no_progress
    manifest = load_or_train(a.env, a.seed, a.ppo_steps, policy_dir, progress)
    ckpts = manifest["checkpoints"]
    returns = evaluate_checkpoints(manifest, policy_dir, a.eval_episodes)
    mi, fi = choose_medium(returns), len(ckpts) - 1
    for i, (c, r) in enumerate(zip(ckpts, returns)):
        mark = " <- medium" * (i == mi) + " <- final" * (i == fi)
        print(f"  checkpoint {c['step']:>9d}: return {r:9.1f}  normalized {normalize(a.env, r):7.3f}{mark}")

    if a.kind == "medium":
        used = [mi]
        data = rollout(load_policy(policy_dir, ckpts[mi]), a.env, a.transitions, a.seed, "medium", progress)
    elif a.kind == "expert":
        used = [fi]
        data = rollout(load_policy(policy_dir, ckpts[fi]), a.env, a.transitions, a.seed, "expert", progress)
    elif a.kind == "medium-expert":
        used, half = [mi, fi], a.transitions // 2
        data = concat([rollout(load_policy(policy_dir, ckpts[mi]), a.env, half, a.seed, "medium", progress),
                       rollout(load_policy(policy_dir, ckpts[fi]), a.env, a.transitions - half, a.seed, "expert",
                               progress)])
    else:
        used = [mi]
        data = replay(policy_dir, manifest, ckpts[mi]["step"], a.transitions)
        if len(data["rewards"]) < a.transitions:
            print(f"medium-replay: training made only {len(data['rewards'])} transitions up to the medium checkpoint "
                  f"(step {ckpts[mi]['step']}), fewer than --transitions {a.transitions}; writing all of them")

    ep_rets, episodes = episode_returns(data)
    pol_ret = [returns[i] for i in used]
    dataset_return = float(np.mean(ep_rets)) if ep_rets else float("nan")
    attrs = {"env_id": a.env, "kind": a.kind, "seed": a.seed, "ppo_steps": a.ppo_steps,
             "ppo_steps_trained": manifest["steps_trained"], "transitions": len(data["rewards"]),
             "episodes": episodes, "complete_episodes": len(ep_rets),
             "policy_checkpoint_step": [ckpts[i]["step"] for i in used],
             "policy_return": pol_ret[0] if len(used) == 1 else pol_ret,
             "policy_normalized_return": (normalize(a.env, pol_ret[0]) if len(used) == 1
                                          else [normalize(a.env, r) for r in pol_ret]),
             "eval_episodes": a.eval_episodes, "dataset_return": dataset_return,
             "dataset_normalized_return": normalize(a.env, dataset_return),
             **versions(), "created_by": "gf tools/make_d4rl_dataset.py"}
    write_hdf5(out, data, attrs)
    summary = {"path": str(out), "kind": a.kind, "transitions": attrs["transitions"], "episodes": episodes,
               "policy_return": attrs["policy_return"], "normalized": attrs["policy_normalized_return"],
               "dataset_return": dataset_return, "dataset_normalized": attrs["dataset_normalized_return"],
               "medium_step": ckpts[mi]["step"]}
    print(json.dumps({k: _nan_to_none(v) for k, v in summary.items()}))
    return summary


if __name__ == "__main__":
    main()
