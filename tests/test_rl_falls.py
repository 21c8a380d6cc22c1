"""The fall analysis (tasks/rl/falls.py): states set from observations step like the env, health reasons, the
recorded episodes match the rollout, and the per-episode errors against numbers computed by hand."""

from __future__ import annotations

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from gf.evaluation import SampleSpec  # noqa: E402
from gf.nets import TemporalUNet  # noqa: E402
from tasks.rl.falls import EpisodeTrace, StateSetter, analyse_episode, record_episodes, summarize_episodes  # noqa: E402
from tasks.rl.module import FlowPlanner  # noqa: E402
from tasks.rl.planner import PlanSettings  # noqa: E402

D, A, H = 11, 3, 8


def test_state_setter_steps_as_the_env_does():
    env = gym.make("Hopper-v5")
    obs, _ = env.reset(seed=3)
    setter = StateSetter("Hopper-v5")
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, size=A).astype(np.float32)
        nxt, _, term, _, _ = env.step(a)
        assert np.allclose(setter.step_from(obs.astype(np.float64), a), nxt, atol=1e-6)
        obs = nxt
        if term:
            break
    setter.close()


def test_fall_reasons_name_the_failed_condition():
    setter = StateSetter("Hopper-v5")
    ok = np.zeros(D)
    ok[0] = 1.25
    assert setter.fall_reason(ok) == "none"
    low = ok.copy()
    low[0] = 0.5
    assert setter.fall_reason(low) == "height"
    tilt = ok.copy()
    tilt[1] = 0.3
    assert setter.fall_reason(tilt) == "angle"
    wild = ok.copy()
    wild[4] = 200.0
    assert setter.fall_reason(wild) == "range"
    setter.close()


class ZeroIDM(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(()))

    def forward(self, s, s_next):
        return torch.zeros(s.shape[0], A) + self.p


def test_analyse_episode_against_hand_computed_errors():
    mean, std = np.full(D, 0.5), np.full(D, 2.0)
    meta = {"state_mean": mean.tolist(), "state_std": std.tolist(), "reward_scale": 400.0, "discount": 0.99}
    L = 9
    obs = np.zeros((L + 1, D))
    obs[:, 0] = 1.25
    obs[:, 5] = np.arange(L + 1) * 0.1  # x velocity
    z = (obs - mean) / std
    plan_steps = np.array([0, 4, 8])
    plans = []
    for t in plan_steps:  # the plan is the reached states (where they exist) plus 0.3 in every coordinate
        p = np.stack([z[min(t + j, L)] for j in range(H)]) + 0.3
        p[0] = z[t]
        plans.append(p)
    tr = EpisodeTrace(obs=obs, actions=np.zeros((L, A)), rewards=np.full(L, 2.0), plans=np.stack(plans),
                      plan_steps=plan_steps, terminated=False)
    setter = StateSetter("Hopper-v5")
    out = analyse_episode(tr, setter, ZeroIDM(), meta, rtg=0.8)
    setter.close()
    assert out["plan_err_1"] == pytest.approx(0.3)
    assert out["plan_err_k"] == pytest.approx(0.3)
    assert out["length"] == L and not out["fell"] and out["fall_reason"] == "none"
    # the planned reward per step: healthy reward 1 + the planned raw x velocity of states 1..H-1, per plan
    rates = [np.mean(1.0 + (p[1:] * std + mean)[:, 5]) for p in plans]
    assert out["plan_reward_rate"] == pytest.approx(np.mean(rates))
    assert out["reached_reward_rate"] == pytest.approx(2.0)
    assert out["target_reward_rate"] == pytest.approx(0.8 * 400 * 0.01)
    s = summarize_episodes([out, dict(out, length=L + 2, **{"return": 20.0})])
    assert s["length_mean"] == pytest.approx(L + 1) and s["episodes"] == 2 and s["falls"] == 0


def test_recorded_episodes_are_the_rollouts():
    torch.manual_seed(0)
    m = FlowPlanner(TemporalUNet(D, H, 8, (1, 2)), D, A, idm_hidden=16)
    m.rl_meta = {"state_mean": [0.0] * D, "state_std": [1.0] * D, "horizon": H, "obs_dim": D, "act_dim": A,
                 "env_id": "Hopper-v5"}
    m.eval()
    settings = PlanSettings(spec=SampleSpec(solver="euler", steps=2, guidance=1.0), replan_every=4)
    traces = record_episodes(m, settings, "Hopper-v5", [11, 12], plan_seed=0, max_episode_steps=10)
    for i, tr in enumerate(traces):
        env = gym.make("Hopper-v5")
        first, _ = env.reset(seed=11 + i)
        assert np.allclose(tr.obs[0], first)
        assert tr.obs.shape == (tr.length + 1, D) and tr.actions.shape == (tr.length, A)
        assert tr.plan_steps.tolist() == list(range(0, tr.length, 4))
        for t, p in zip(tr.plan_steps, tr.plans):  # the current state is held in every plan (algo:sampling_rl)
            assert np.allclose(p[0], tr.obs[t], atol=1e-5)
        for k in range(tr.length):  # the env replayed with the recorded actions reaches the recorded states
            nxt, r, *_ = env.step(tr.actions[k].astype(np.float32))
            assert np.allclose(nxt, tr.obs[k + 1]) and r == pytest.approx(tr.rewards[k])
