"""The RL planner's parts: training with the current state known, exact known states in plans, the IDM,
best-IDM selection, replanning / warm starts, and vector-env rollouts that count every reward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gf.evaluation import SampleSpec
from gf.nets import TemporalUNet
from gf.paths import CosineDiffusionScheduler
from tasks.rl.module import DiffusionPlanner, FlowPlanner, first_state_known
from tasks.rl.planner import PlanSettings, Planner

H, D, A = 8, 5, 2


def tiny(kind: str = "flow", **kw):
    torch.manual_seed(0)
    net = TemporalUNet(D, H, 8, (1, 2))
    if kind == "flow":
        m = FlowPlanner(net, D, A, idm_hidden=16, **kw)
    else:
        m = DiffusionPlanner(net, D, A, scheduler=CosineDiffusionScheduler(20), idm_hidden=16, **kw)
    m.rl_meta = {"state_mean": [0.5] * D, "state_std": [2.0] * D, "horizon": H, "obs_dim": D, "act_dim": A,
                 "env_id": "Hopper-v5"}
    m.log = lambda *a, **k: None
    return m.eval()


def batch(b=4, valid=H):
    mask = torch.zeros(b, H, dtype=torch.bool)
    mask[:, :valid] = True
    return {"x": torch.randn(b, H, D), "cond": torch.rand(b, 1), "actions": torch.randn(b, H, A), "mask": mask}


class Spy(torch.nn.Module):
    """Records the inputs and returns a constant, large at the known position 0 only."""

    def __init__(self):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(()))
        self.inputs = []

    def forward(self, t, x, cond=None, null_mask=None):
        self.inputs.append(x.detach().clone())
        out = torch.zeros_like(x) + self.p
        out[:, 0] = 1e3
        return out


@pytest.mark.parametrize("kind", ["flow", "diffusion"])
def test_training_holds_the_first_state_and_leaves_it_out_of_the_loss(kind):
    m = tiny(kind)
    m.net = Spy()
    b = batch()
    loss = m.loss(b["x"], b["cond"], known=first_state_known(b["x"]))
    assert torch.equal(m.net.inputs[0][:, 0], b["x"][:, 0])  # x_t holds the clean current state
    assert float(loss.detach()) < 1e2  # the 1e3 output at the known position does not count
    loss_all = m.loss(b["x"], b["cond"])
    assert float(loss_all.detach()) > 1e4


@pytest.mark.parametrize("kind,solver", [("flow", "euler"), ("flow", "midpoint"), ("flow", "dopri5"),
                                         ("diffusion", "ddpm"), ("diffusion", "ddim")])
def test_plans_keep_the_current_state_exactly(kind, solver):
    m = tiny(kind)
    s = torch.randn(3, D)
    settings = PlanSettings(rtg=0.7, spec=SampleSpec(guidance=2.0, steps=4, solver=solver, temperature=0.25))
    planner = Planner(m, settings, num_envs=3, seed=0)
    plan = planner.plan(s)
    assert plan.shape == (3, H, D)
    assert torch.equal(plan[:, 0], s)
    assert planner.stats.plans == 1 and planner.stats.nfe[0] >= 4


def test_act_normalizes_clips_and_replans_every_k():
    m = tiny()
    planner = Planner(m, PlanSettings(SampleSpec(steps=2), replan_every=3), num_envs=2, action_low=np.full(A, -0.1),
                      action_high=np.full(A, 0.1), seed=0)
    obs = np.random.default_rng(0).normal(size=(2, D)).astype(np.float32)
    for step in range(7):
        a = planner.act(obs, np.array([0, 1]), step)
        assert a.shape == (2, A) and np.all(np.abs(a) <= 0.1 + 1e-7)
    assert planner.stats.plans == 3  # steps 0, 3, 6
    # the plan's first state is the normalized observation
    torch.testing.assert_close(planner.plans[:, 0], (torch.as_tensor(obs) - 0.5) / 2.0)


@pytest.mark.parametrize("solver", ["euler", "ancestral", "sde"])
def test_warm_start_starts_from_the_shifted_previous_plan(solver):
    m = tiny()
    planner = Planner(m, PlanSettings(SampleSpec(steps=10, solver=solver, temperature=0.5), replan_every=2,
                                      warm_start=0.6), num_envs=1, seed=0)
    obs = np.zeros((1, D), dtype=np.float32)
    planner.act(obs, np.array([0]), 0)
    planner.act(obs, np.array([0]), 1)
    planner.act(obs, np.array([0]), 2)
    assert planner.stats.nfe == [10, 4]  # the warm replan integrates [0.6, 1] with ceil(10 * 0.4) steps
    assert torch.equal(planner.plans[0, 0], torch.full((D,), -0.25))  # the known state, (0 - 0.5) / 2


def test_settings_validation():
    with pytest.raises(ValueError, match="steps"):
        SampleSpec(steps=0)
    with pytest.raises(TypeError, match="SampleSpec"):
        PlanSettings(spec={"steps": 2})
    with pytest.raises(ValueError, match="--warm-start"):
        PlanSettings(warm_start=1.5)
    with pytest.raises(ValueError, match="--replan-every"):
        Planner(tiny(), PlanSettings(replan_every=H), num_envs=1)
    m = tiny()
    m.rl_meta = {}
    with pytest.raises(KeyError, match="state_mean"):
        Planner(m, PlanSettings(), num_envs=1)


def test_idm_loss_uses_valid_pairs_only_and_learns():
    m = tiny(idm_pairs_per_window=None)
    b = batch(valid=3)
    b["actions"][:, 3:] = 1e6  # padding: must not count
    assert float(m.idm_loss(b).detach()) < 1e3
    # a linear inverse dynamics is learned by the training step
    torch.manual_seed(0)
    W = torch.randn(2 * D, A)
    m = tiny(idm_pairs_per_window=4)
    m.train()
    opt = torch.optim.Adam(m.idm.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        b = batch(b=32)
        b["actions"][:, :-1] = torch.cat([b["x"][:, :-1], b["x"][:, 1:]], -1) @ W
        loss = m.idm_loss(b)
        first = float(loss) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.2 * first


def test_best_idm_is_kept_and_saved():
    m = tiny()

    class T:
        sanity_checking = False
        world_size = 1
        precision = "32-true"

    m._trainer = T()
    b1, b2 = batch(b=4), batch(b=6, valid=5)
    for b in (b1, b2):
        b["actions"].zero_()

    def validate():
        for i, b in enumerate((b1, b2)):
            m.validation_step(b, i)
        m.on_validation_epoch_end()

    validate()
    with torch.no_grad():
        expected = (4 * float(m.idm_loss(b1)) + 6 * float(m.idm_loss(b2))) / 10
    assert m.idm_best_loss == pytest.approx(expected, rel=1e-5)
    best = {k: v.clone() for k, v in m.idm.state_dict().items()}
    with torch.no_grad():  # much worse weights: the best stays
        for p in m.idm.parameters():
            p.add_(1.0)
    validate()
    assert m.idm_best_loss == pytest.approx(expected, rel=1e-5)
    assert all(torch.equal(best[k], m.idm_best[k]) for k in best)
    with torch.no_grad():  # a perfect IDM for zero actions: the new best
        m.idm.mlp[-1].weight.zero_()
        m.idm.mlp[-1].bias.zero_()
    validate()
    assert m.idm_best_loss == 0.0
    ckpt = {}
    m.on_save_checkpoint(ckpt)
    fresh = tiny()
    fresh.on_load_checkpoint(ckpt)
    idm = fresh.inverse_dynamics()
    assert not idm.training and float(idm.mlp[-1].weight.abs().sum()) == 0.0
    assert fresh.rl_meta["horizon"] == H and fresh.idm_best_loss == 0.0


def test_configure_optimizers_gives_the_idm_its_own_rate():
    m = tiny(idm_lr=3e-5)
    opt = m.configure_optimizers()
    assert [g["lr"] for g in opt.param_groups] == [1e-4, 3e-5]


gym = pytest.importorskip("gymnasium")


class ZeroPlanner:
    """Acts with zero actions; counts calls (stands in for a trained planner)."""

    def __init__(self, n, low, high):
        self.calls = []

    def act(self, obs, ids, step):
        self.calls.append((step, list(ids)))
        return np.zeros((len(ids), 3), dtype=np.float32)


class PushPlanner(ZeroPlanner):
    """Constant actions, different per episode, so episodes end at different steps (falls and time-outs)."""

    ACTIONS = np.array([[1.0, -1.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 1.0, -1.0]], dtype=np.float32)

    def act(self, obs, ids, step):
        self.calls.append((step, list(ids)))
        return self.ACTIONS[ids]


def test_rollout_counts_every_reward_and_stops_finished_episodes():
    from tasks.rl.rollout import rollout

    res, planner = rollout(PushPlanner, "Hopper-v5", [5, 6, 7], max_episode_steps=60, progress=False)
    assert len(set(res.lengths.tolist())) > 1  # episodes ended at different steps
    for i in range(3):  # the same episodes stepped by hand
        env = gym.make("Hopper-v5", max_episode_steps=60)
        env.reset(seed=5 + i)
        total, n, done = 0.0, 0, False
        while not done:
            _, r, term, trunc, _ = env.step(PushPlanner.ACTIONS[i])
            total += r
            n += 1
            done = term or trunc
        assert res.lengths[i] == n
        assert res.returns[i] == pytest.approx(total, rel=1e-9)
    steps = [s for s, _ in planner.calls]
    assert steps == list(range(int(res.lengths.max())))
    for step, ids in planner.calls:  # only live episodes are planned for
        assert all(res.lengths[i] > step for i in ids)


def test_rollout_bad_env():
    from tasks.rl.rollout import rollout

    with pytest.raises(ValueError, match="--env 'NoSuchEnv-v0'"):
        rollout(ZeroPlanner, "NoSuchEnv-v0", [0])


def _args(**kw):
    import argparse

    base = dict(seed=0, precision=None, solver=None, steps=[10], nfe=None, noise_std=None, temperature=None,
                sde_diffusion=None, sde_norm=None, sde_last_step=None, ddim_eps=None, clip_x1=None)
    return argparse.Namespace(**{**base, **kw})


def test_evaluation_specs_and_their_errors():
    from gf.evaluation import sampling_specs
    from tasks.rl.rollout import episode_seeds

    flow = sampling_specs(_args(), tiny())
    assert [(s.solver, s.steps, s.fields().get("temperature")) for s in flow] == [("euler", 10, None)]
    assert flow[0].guidance == 1.5  # FlowPlanner's sampling default: euler, 10 steps, w 1.5
    diff = sampling_specs(_args(solver=["ddpm", "ddim", "sde"], temperature=[0.1, 0.5]), tiny("diffusion"))
    assert {(s.solver, s.fields().get("temperature")) for s in diff} == {
        ("ddpm", 0.1), ("ddpm", 0.5), ("ddim", None), ("sde", 0.1), ("sde", 0.5)}
    assert all(s.temperature == 0.5 for s in sampling_specs(_args(solver=["ddpm"]), tiny("diffusion")))  # the module's
    with pytest.raises(ValueError, match="--temperature is read by"):
        sampling_specs(_args(solver=["ddim"], temperature=[0.5]), tiny("diffusion"))
    m = tiny("diffusion")
    (spec,) = sampling_specs(_args(solver=["ddpm"], steps=[30]), m)
    with pytest.raises(ValueError, match="trained on 20 diffusion steps"):
        Planner(m, PlanSettings(spec), num_envs=1).plan(torch.zeros(1, D))
    # the episodes of two evaluation seeds are different starts; episode i is the same in any chunk
    assert episode_seeds(0, 0, 4)[2:] == episode_seeds(0, 2, 2) and not set(episode_seeds(0, 0, 20)) & set(
        episode_seeds(1, 0, 20))


def test_clipping_x1_bounds_diffusion_plans():
    """The 200-step cosine schedule's first step (alpha 2.5e-4) amplifies eps errors; clip_x1 bounds the plan."""
    m = tiny("diffusion")
    m.scheduler = CosineDiffusionScheduler(200)
    from gf.paths import AffineGaussianPath

    m.path = AffineGaussianPath(m.scheduler)
    s = torch.zeros(2, D)
    with torch.no_grad():  # an untrained net's eps is far from the noise: an extreme case of a net's error
        m.net.final[-1].bias.fill_(3.0)
    spec = SampleSpec(steps=200, solver="ddpm", temperature=0.5)
    loose = Planner(m, PlanSettings(spec), num_envs=2).plan(s)
    tight = Planner(m, PlanSettings(spec.replace(clip_x1=5.0)), num_envs=2).plan(s)
    assert float(loose.abs().max()) > 50 and float(tight.abs().max()) <= 5.0 + 1e-4


def test_planning_defaults_and_their_errors():
    from tasks.rl.module import PLANNING_DEFAULTS, check_planning

    assert tiny().planning == PLANNING_DEFAULTS == {"rtg": 0.8, "replan_every": 1, "warm_start": None}
    assert tiny(planning={"replan_every": 4}).planning == {"rtg": 0.8, "replan_every": 4, "warm_start": None}
    assert tiny("diffusion", planning={"rtg": 0.5, "warm_start": 0.5}).planning["warm_start"] == 0.5
    with pytest.raises(ValueError, match=r"FlowPlanner planning.replan_every: an integer >= 1, got 0"):
        tiny(planning={"replan_every": 0})
    with pytest.raises(ValueError, match=r"FlowPlanner planning.horizon: unknown key; known keys: rtg, replan_every"):
        tiny(planning={"horizon": 4})
    with pytest.raises(ValueError, match=r"X planning.warm_start: a flow time in \(0, 1\)"):
        check_planning({"warm_start": 1.5}, "X")
    with pytest.raises(TypeError, match="X planning must be a mapping"):
        check_planning([4], "X")
