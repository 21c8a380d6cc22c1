"""Training-time distributions and the v loss weighting (gf.training.time_sampling)."""

import pytest
import torch

from gf.module import GuidedFlowModule
from gf.nets import MLPVelocityNet
from gf.paths import CondOTScheduler, CosineScheduler, VPScheduler, cosine_alpha_bars
from gf.training.time_sampling import loss_weight, parse_time_sampler

SCHEDULERS = [CondOTScheduler(), CosineScheduler(), VPScheduler()]


def test_uniform_draws_what_training_always_drew():
    s = parse_time_sampler("uniform", CondOTScheduler())
    a = s.sample(5, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a, torch.rand(5, generator=torch.Generator().manual_seed(0)))


def test_logit_normal_moments():
    t = parse_time_sampler("logit_normal:0.5:0.8", CondOTScheduler()).sample(200000, generator=torch.Generator()
                                                                              .manual_seed(0))
    z = torch.logit(t.double())
    assert abs(float(z.mean()) - 0.5) < 0.01 and abs(float(z.std()) - 0.8) < 0.01


@pytest.mark.parametrize("sched", SCHEDULERS, ids=["ot", "cs", "vp"])
def test_cosine_knots_sit_at_the_ddpm_noise_levels(sched):
    s = parse_time_sampler("knots:cosine:200", sched)
    ab = cosine_alpha_bars(200)
    c = sched(s.times)
    c0 = sched(torch.tensor(1e-9, dtype=torch.float64))
    inside = ab / (1 - ab) > c0.alpha_t**2 / c0.sigma_t**2  # VP's t = 0 is not pure noise: the noisiest knot is beyond it
    assert int((~inside).sum()) <= 1 and all(float(v) < 1e-6 for v in s.times[~inside])  # ... and sits at its start
    torch.testing.assert_close((c.alpha_t**2 / c.sigma_t**2)[inside], (ab / (1 - ab))[inside], rtol=1e-6, atol=0)
    if isinstance(sched, CondOTScheduler):  # closed form on FM-OT
        torch.testing.assert_close(s.times, ab.sqrt() / (ab.sqrt() + (1 - ab).sqrt()))
    t = s.sample(1000, generator=torch.Generator().manual_seed(0))
    assert set(t.double().tolist()) <= set(s.times.float().double().tolist())


def test_bad_specs():
    for bad in ("normal", "logit_normal:0", "knots:linear:10", "logit_normal:0:-1"):
        with pytest.raises(ValueError, match="train_time"):
            parse_time_sampler(bad, CondOTScheduler())
    with pytest.raises(ValueError, match="GuidedFlowModule loss_weighting must be one of none, v"):
        GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1), loss_weighting="eps")


@pytest.mark.parametrize("sched", SCHEDULERS, ids=["ot", "cs", "vp"])
def test_v_weighting_turns_a_velocity_error_into_a_v_error(sched):
    """With x given, u = A x + B v on the variance-preserving rescaling: the weight is 1 / B^2."""
    t = torch.tensor([0.1, 0.4, 0.8], dtype=torch.float64)
    c = sched(t)
    n = torch.sqrt(c.alpha_t**2 + c.sigma_t**2)
    x1, x0 = torch.randn(3, dtype=torch.float64), torch.randn(3, dtype=torch.float64)
    v = (c.alpha_t * x0 - c.sigma_t * x1) / n
    u = c.d_alpha_t * x1 + c.d_sigma_t * x0
    x = c.alpha_t * x1 + c.sigma_t * x0
    A = (c.d_alpha_t * c.alpha_t + c.d_sigma_t * c.sigma_t) / n**2
    B = (c.d_sigma_t * c.alpha_t - c.d_alpha_t * c.sigma_t) / n
    torch.testing.assert_close(u, A * x + B * v)
    torch.testing.assert_close(loss_weight(c, "v"), 1 / B**2)
    if isinstance(sched, CondOTScheduler):
        torch.testing.assert_close(loss_weight(c, "v"), t**2 + (1 - t) ** 2)
    assert loss_weight(c, "none") is None


def test_weighted_loss_of_a_module():
    torch.manual_seed(0)
    net = MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1)
    plain = GuidedFlowModule(net)
    weighted = GuidedFlowModule(net, loss_weighting="v", train_time="knots:cosine:200")
    x1, y = torch.randn(64, 2), torch.randint(0, 3, (64,))
    a = plain.loss(x1, y, generator=torch.Generator().manual_seed(1))
    b = weighted.loss(x1, y, generator=torch.Generator().manual_seed(1))
    assert torch.isfinite(b) and not torch.allclose(a, b)


@pytest.mark.parametrize("path", ["ot", "cs"])
def test_loss_weighting_alone_weights_each_squared_error_by_its_hand_written_weight(path):
    """Only ``loss_weighting`` differs (same net, batch, generator, train_time): with "v" the loss is the mean of
    the per-sample squared velocity errors times (alpha^2 + sigma^2) / (d_alpha sigma - alpha d_sigma)^2, which is
    t^2 + (1 - t)^2 on FM-OT and the constant 4 / pi^2 on FM-CS; with "none" it is their plain mean."""
    import math

    sched = {"ot": CondOTScheduler(), "cs": CosineScheduler()}[path]
    torch.manual_seed(0)
    net = MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1).double()
    seen = []
    net.register_forward_hook(lambda mod, args, out: seen.append((args[0], args[1], out)))
    x1, y = torch.randn(64, 2, dtype=torch.float64), torch.randint(0, 3, (64,))
    losses = {}
    for weighting in ("none", "v"):
        module = GuidedFlowModule(net, scheduler=sched, loss_weighting=weighting)
        losses[weighting] = module.loss(x1, y, generator=torch.Generator().manual_seed(1))
    # the draws, by hand: t ~ U[0, 1] then x0 ~ N(0, I) from the generator (the net's inputs confirm them)
    g = torch.Generator().manual_seed(1)
    t = torch.rand(64, generator=g, dtype=torch.float64)
    x0 = torch.randn(64, 2, generator=g, dtype=torch.float64)
    if path == "ot":
        alpha, sigma, d_alpha, d_sigma = t, 1 - t, torch.ones_like(t), -torch.ones_like(t)
        weight = t**2 + (1 - t) ** 2
    else:
        alpha, sigma = torch.sin(math.pi * t / 2), torch.cos(math.pi * t / 2)
        d_alpha, d_sigma = math.pi / 2 * sigma, -math.pi / 2 * alpha
        weight = torch.full_like(t, 4 / math.pi**2)
    x_t, u = alpha[:, None] * x1 + sigma[:, None] * x0, d_alpha[:, None] * x1 + d_sigma[:, None] * x0
    assert len(seen) == 2
    for t_seen, x_seen, _ in seen:
        torch.testing.assert_close(t_seen.reshape(-1), t)
        torch.testing.assert_close(x_seen, x_t)
    torch.testing.assert_close(seen[0][2], seen[1][2])  # one prediction: the same null-condition draw too
    err = ((seen[0][2] - u) ** 2)
    torch.testing.assert_close(losses["none"], err.mean(), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(losses["v"], (weight[:, None] * err).mean(), rtol=1e-12, atol=1e-12)
    assert not torch.allclose(losses["v"], losses["none"])
