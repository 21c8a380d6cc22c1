"""Why a planner's episodes end: record every plan and step of a rollout and split the error by part.

For each episode (:func:`record_episodes`, then :func:`analyse_episode`):

* **the plan against the states reached**: at a replan at step ``t`` with plan ``s_hat_t..s_hat_{t+H-1}``
  (normalized), the RMS error (over state dims, in the data's standard deviations) of ``s_hat_{t+j}`` against the
  observed ``s_{t+j}``, ``j = 1..k`` (``k = replan_every``): ``plan_err_1`` the next state, ``plan_err_k`` the last
  one acted on;
* **the IDM on the plans against the IDM on data**: the env is put in a state (:class:`StateSetter`, MuJoCo's
  ``set_state`` from an observation), the IDM's action for the pair ``(s, s')`` is applied and the RMS error of the
  state reached against ``s'`` is taken (``reach_err``). On the plans' own consecutive pairs ``(s_hat_j, s_hat_{j+1})``
  this measures whether a plan is a trajectory the IDM can follow; on the dataset's transitions
  (:func:`idm_on_data`) it is the IDM's floor, since those pairs are feasible by construction;
* **the plan's implied return against the target**: the reward per step the planned states imply,
  ``healthy_reward + v_x`` (the locomotion reward without its small control cost; ``v_x`` the first velocity
  coordinate of the observation), against the constant rate the target implies, ``g * reward_scale * (1 - gamma)``,
  and against the rate reached;
* **the fall**: the step, and which of the env's health conditions failed (Hopper-v5 and Walker2d-v5: the height
  ``z = obs[0]`` and the torso angle ``obs[1]`` ranges, or a state outside +-100), with the state's largest
  z-score under the data's statistics.

All of it is measured, nothing is inferred: the note says which part falls short by comparing these numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from tasks.rl.planner import PlanSettings, Planner
from tasks.rl.rollout import make_envs, rollout

__all__ = ["EpisodeTrace", "StateSetter", "RecordingPlanner", "record_episodes", "analyse_episode", "idm_on_data",
           "reach_errors", "summarize_episodes"]


@dataclass
class EpisodeTrace:
    """One episode: raw observations ``(L + 1, D)`` (the reset's first), actions ``(L, A)``, rewards ``(L,)``, the
    plans made ``(P, H, D)`` (normalized) at steps ``plan_steps`` ``(P,)``, and whether it terminated (fell)."""

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    plans: np.ndarray
    plan_steps: np.ndarray
    terminated: bool

    @property
    def length(self) -> int:
        return int(self.rewards.shape[0])


class RecordingPlanner(Planner):
    """A :class:`tasks.rl.planner.Planner` that keeps every plan it makes, per environment."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.records: dict[int, list[tuple[int, np.ndarray]]] = {}

    def act(self, obs: np.ndarray, env_ids: np.ndarray, step: int) -> np.ndarray:
        a = super().act(obs, env_ids, step)
        if step % int(self.s.replan_every) == 0:
            plans = self.plans[torch.as_tensor(env_ids, dtype=torch.long, device=self.device)].cpu().numpy()
            for i, e in enumerate(env_ids):
                self.records.setdefault(int(e), []).append((step, plans[i].copy()))
        return a


def record_episodes(module, settings: PlanSettings, env_id: str, seeds: list[int], plan_seed: int,
                    max_episode_steps: int | None = None, progress: bool | str = False) -> list[EpisodeTrace]:
    """Run one episode per reset seed (in parallel, as ``gf evaluate --task rl`` does) and record each."""
    steps: dict[int, list] = {}
    first: dict[int, np.ndarray] = {}

    def observer(step, ids, obs, actions, next_obs, rewards, terminated, truncated):
        for i, e in enumerate(ids):
            e = int(e)
            if step == 0:
                first[e] = np.asarray(obs[i], dtype=np.float64).copy()
            steps.setdefault(e, []).append((np.asarray(next_obs[i], dtype=np.float64).copy(),
                                            np.asarray(actions[i], dtype=np.float64).copy(), float(rewards[i]),
                                            bool(terminated[i])))

    holder = {}

    def factory(n, low, high):
        holder["p"] = RecordingPlanner(module, settings, n, low, high, seed=plan_seed)
        return holder["p"]

    rollout(factory, env_id, seeds, max_episode_steps=max_episode_steps, progress=progress, observer=observer)
    out = []
    for e in range(len(seeds)):
        rec = steps[e]
        plans = holder["p"].records.get(e, [])
        out.append(EpisodeTrace(
            obs=np.stack([first[e]] + [r[0] for r in rec]), actions=np.stack([r[1] for r in rec]),
            rewards=np.array([r[2] for r in rec]), plans=np.stack([p for _, p in plans]),
            plan_steps=np.array([s for s, _ in plans], dtype=np.int64), terminated=rec[-1][3]))
    return out


class StateSetter:
    """Puts a MuJoCo locomotion env (observations without the x position: ``qpos[1:]`` then ``qvel``, gymnasium's
    v5 default) into the state an observation describes, and steps it once."""

    def __init__(self, env_id: str) -> None:
        import gymnasium as gym

        self.env = gym.make(env_id)
        self.env.reset(seed=0)
        u = self.env.unwrapped
        if not hasattr(u, "set_state"):
            raise ValueError(f"{env_id}: not a MuJoCo env (no set_state); the fall analysis needs one")
        self.nq, self.nv = int(u.model.nq), int(u.model.nv)
        self.obs_dim = int(self.env.observation_space.shape[0])
        if self.obs_dim != self.nq - 1 + self.nv:
            raise ValueError(f"{env_id}: observation dim {self.obs_dim} is not qpos[1:] + qvel "
                             f"({self.nq - 1} + {self.nv}); the fall analysis reads states as gymnasium's v5 default")
        self.healthy_reward = float(getattr(u, "_healthy_reward", 0.0))
        self.healthy_z = getattr(u, "_healthy_z_range", None)
        self.healthy_angle = getattr(u, "_healthy_angle_range", None)
        self.healthy_state = getattr(u, "_healthy_state_range", None)

    def step_from(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The observation after ``action`` from the state ``obs`` (x position 0; it does not enter the dynamics)."""
        u = self.env.unwrapped
        qpos = np.concatenate([[0.0], obs[: self.nq - 1]])
        qvel = np.asarray(obs[self.nq - 1: self.nq - 1 + self.nv], dtype=np.float64)
        u.set_state(qpos, qvel)
        u.do_simulation(np.clip(action, self.env.action_space.low, self.env.action_space.high), u.frame_skip)
        return np.asarray(u._get_obs(), dtype=np.float64)

    def fall_reason(self, obs: np.ndarray) -> str:
        """Which health condition ``obs`` fails (``"height"``, ``"angle"``, ``"range"``), or ``"none"``."""
        if self.healthy_z is not None and not self.healthy_z[0] < obs[0] < self.healthy_z[1]:
            return "height"
        if self.healthy_angle is not None and not self.healthy_angle[0] < obs[1] < self.healthy_angle[1]:
            return "angle"
        if self.healthy_state is not None and not np.all((self.healthy_state[0] < obs[1:]) &
                                                         (obs[1:] < self.healthy_state[1])):
            return "range"
        return "none"

    def close(self) -> None:
        self.env.close()


def _rms(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((a - b) ** 2, axis=-1))


@torch.inference_mode()
def reach_errors(setter: StateSetter, idm, mean: np.ndarray, std: np.ndarray, s: np.ndarray,
                 s_next: np.ndarray) -> np.ndarray:
    """For raw state pairs ``(s, s')`` ``(N, D)``: the RMS error (in data standard deviations) of the state reached
    from ``s`` with the IDM's action for ``(s, s')`` against ``s'``."""
    dev = next(idm.parameters()).device
    norm = lambda v: torch.as_tensor((v - mean) / std, dtype=torch.float32, device=dev)  # noqa: E731
    actions = idm(norm(s), norm(s_next)).cpu().numpy().astype(np.float64)
    reached = np.stack([setter.step_from(s[i], actions[i]) for i in range(len(s))])
    return _rms((reached - mean) / std, (s_next - mean) / std)


def analyse_episode(tr: EpisodeTrace, setter: StateSetter, idm, meta: dict, rtg: float,
                    max_pairs: int = 64) -> dict:
    """The per-episode numbers of the module docstring for one recorded episode."""
    mean, std = np.asarray(meta["state_mean"], np.float64), np.asarray(meta["state_std"], np.float64)
    z = (tr.obs - mean) / std
    k = int(np.diff(tr.plan_steps).min()) if len(tr.plan_steps) > 1 else 1
    err1, errk, reach, rate_plan = [], [], [], []
    for t, plan in zip(tr.plan_steps, tr.plans):
        j_max = min(k, tr.length - int(t))
        if j_max >= 1:
            err1.append(float(_rms(plan[1], z[t + 1])))
            errk.append(float(_rms(plan[j_max], z[t + j_max])))
        raw = plan * std + mean
        rate_plan.append(float(np.mean(setter.healthy_reward + raw[1:, setter.nq - 1])))
    # the IDM on the plans' own pairs: a subsample of (s_hat_j, s_hat_j+1), j < k, over the episode's plans
    pairs = [(p[j] * std + mean, p[j + 1] * std + mean) for p in tr.plans for j in range(k)]
    if pairs:
        pick = np.linspace(0, len(pairs) - 1, min(max_pairs, len(pairs))).round().astype(int)
        s, s2 = np.stack([pairs[i][0] for i in pick]), np.stack([pairs[i][1] for i in pick])
        reach = reach_errors(setter, idm, mean, std, s, s2).tolist()
    final = tr.obs[-1]
    scale, gamma = float(meta.get("reward_scale") or float("nan")), float(meta.get("discount") or float("nan"))
    n_last = max(1, min(len(err1), 8))
    return {
        "length": tr.length, "fell": bool(tr.terminated), "fall_reason": setter.fall_reason(final) if tr.terminated
        else "none", "final_height": float(final[0]), "final_angle": float(final[1]),
        "final_max_abs_z": float(np.max(np.abs(z[-1]))), "final_max_z_dim": int(np.argmax(np.abs(z[-1]))),
        "mean_abs_z": float(np.mean(np.abs(z))),
        "plan_err_1": float(np.mean(err1)) if err1 else float("nan"),
        "plan_err_k": float(np.mean(errk)) if errk else float("nan"),
        "plan_err_1_first": float(np.mean(err1[:n_last])) if err1 else float("nan"),
        "plan_err_1_last": float(np.mean(err1[-n_last:])) if err1 else float("nan"),
        "idm_reach_err_plans": float(np.mean(reach)) if reach else float("nan"),
        "plan_reward_rate": float(np.mean(rate_plan)), "reached_reward_rate": float(np.mean(tr.rewards)),
        "target_reward_rate": float(rtg * scale * (1 - gamma)),
        "return": float(np.sum(tr.rewards)),
    }


@torch.inference_mode()
def idm_on_data(setter: StateSetter, idm, meta: dict, observations: np.ndarray, actions: np.ndarray,
                next_observations: np.ndarray, count: int = 256, seed: int = 0) -> dict:
    """The IDM's floor on ``count`` dataset transitions: its action error (RMS) and its reach error."""
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(observations), size=min(count, len(observations)), replace=False))
    mean, std = np.asarray(meta["state_mean"], np.float64), np.asarray(meta["state_std"], np.float64)
    s, s2, a = observations[idx].astype(np.float64), next_observations[idx].astype(np.float64), actions[idx]
    dev = next(idm.parameters()).device
    norm = lambda v: torch.as_tensor((v - mean) / std, dtype=torch.float32, device=dev)  # noqa: E731
    pred = idm(norm(s), norm(s2)).cpu().numpy()
    return {"transitions": int(len(idx)), "idm_action_rmse": float(np.sqrt(np.mean((pred - a) ** 2))),
            "idm_reach_err_data": float(np.mean(reach_errors(setter, idm, mean, std, s, s2)))}


def summarize_episodes(eps: list[dict]) -> dict:
    """Mean (and, for the return and the length, the standard error) of every numeric field over episodes; the
    lengths and fall reasons as lists."""
    out: dict = {"episodes": len(eps), "lengths": [e["length"] for e in eps],
                 "fall_reasons": [e["fall_reason"] for e in eps], "falls": int(sum(e["fell"] for e in eps))}
    for key, v in eps[0].items():
        if isinstance(v, float):
            vals = np.array([e[key] for e in eps], dtype=np.float64)
            out[key] = float(np.nanmean(vals))
    n = len(eps)
    for key in ("length", "return"):
        vals = np.array([e[key] for e in eps], dtype=np.float64)
        out[f"{key}_mean"] = float(vals.mean())
        out[f"{key}_se"] = float(vals.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return out
