import math

import pytest
import torch

from gf.paths import AffineGaussianPath, CondOTScheduler, CosineScheduler, Scheduler, VPScheduler

SCHEDULERS = [CondOTScheduler(), CosineScheduler(), VPScheduler()]
IDS = ["ot", "cosine", "vp"]


def at(s: Scheduler, t: float):
    return s(torch.tensor(t, dtype=torch.float64))


@pytest.mark.parametrize("sched", [CondOTScheduler(), CosineScheduler()], ids=["ot", "cosine"])
def test_flow_schedulers_boundaries_exact(sched):
    c0, c1 = at(sched, 0.0), at(sched, 1.0)
    assert float(c0.alpha_t) == 0.0 and float(c1.sigma_t) == pytest.approx(0.0, abs=1e-15)
    assert float(c1.alpha_t) == pytest.approx(1.0, abs=1e-15) and float(c0.sigma_t) == 1.0


def test_vp_boundaries():
    s = VPScheduler(beta_min=0.1, beta_max=20.0)
    zeta1 = math.exp(-(20.0 - 0.1) / 4 - 0.1 / 2)
    c0, c1 = at(s, 0.0), at(s, 1.0)
    assert float(c0.alpha_t) == pytest.approx(zeta1, rel=1e-12)
    assert float(c0.alpha_t) == pytest.approx(0.0066, abs=1e-4)  # only near 0
    assert float(c0.sigma_t) == pytest.approx(math.sqrt(1 - zeta1**2), rel=1e-12)
    assert float(c1.alpha_t) == 1.0 and float(c1.sigma_t) == 0.0
    t = torch.linspace(0, 1, 11, dtype=torch.float64)
    c = s(t)
    assert torch.allclose(c.alpha_t**2 + c.sigma_t**2, torch.ones_like(t))  # variance preserving


def test_vp_rejects_bad_betas():
    with pytest.raises(ValueError, match="beta_min"):
        VPScheduler(beta_min=5.0, beta_max=1.0)


@pytest.mark.parametrize("sched", SCHEDULERS, ids=IDS)
def test_derivatives_match_finite_differences(sched):
    t = torch.linspace(0.02, 0.98, 25, dtype=torch.float64)
    h = 1e-6
    cp, cm, c = sched(t + h), sched(t - h), sched(t)
    assert torch.allclose(c.d_alpha_t, (cp.alpha_t - cm.alpha_t) / (2 * h), rtol=1e-6, atol=1e-8)
    assert torch.allclose(c.d_sigma_t, (cp.sigma_t - cm.sigma_t) / (2 * h), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("sched", SCHEDULERS, ids=IDS)
def test_path_sample_and_velocity(sched):
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(16, 3, generator=g, dtype=torch.float64), torch.randn(16, 3, generator=g, dtype=torch.float64)
    t = torch.rand(16, generator=g, dtype=torch.float64) * 0.96 + 0.02
    path = AffineGaussianPath(sched)
    ps = path.sample(x0, x1, t)
    c = sched(t[:, None])
    assert torch.allclose(ps.x_t, c.alpha_t * x1 + c.sigma_t * x0)
    h = 1e-6
    fd = (path.sample(x0, x1, t + h).x_t - path.sample(x0, x1, t - h).x_t) / (2 * h)
    assert torch.allclose(ps.dx_t, fd, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("sched", SCHEDULERS, ids=IDS)
def test_parametrisation_conversions_are_exact(sched):
    g = torch.Generator().manual_seed(1)
    x0, x1 = torch.randn(32, 4, generator=g, dtype=torch.float64), torch.randn(32, 4, generator=g, dtype=torch.float64)
    t = torch.rand(32, generator=g, dtype=torch.float64) * 0.9 + 0.05
    path = AffineGaussianPath(sched)
    ps = path.sample(x0, x1, t)
    u, x = ps.dx_t, ps.x_t
    sigma = sched(t[:, None]).sigma_t
    assert torch.allclose(path.epsilon_to_velocity(x0, x, t), u)
    assert torch.allclose(path.velocity_to_epsilon(u, x, t), x0)
    assert torch.allclose(path.x1_to_velocity(x1, x, t), u)
    assert torch.allclose(path.velocity_to_x1(u, x, t), x1)
    assert torch.allclose(path.epsilon_to_x1(x0, x, t), x1)
    assert torch.allclose(path.x1_to_epsilon(x1, x, t), x0)
    score = -x0 / sigma  # grad log N(x | alpha x1, sigma^2 I)
    assert torch.allclose(path.score_to_velocity(score, x, t), u)  # Lemma 1
    assert torch.allclose(path.velocity_to_score(u, x, t), score)


def test_path_checks_inputs():
    with pytest.raises(TypeError, match="Scheduler"):
        AffineGaussianPath("ot")
    path = AffineGaussianPath(CondOTScheduler())
    with pytest.raises(ValueError, match="same shape"):
        path.sample(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2))
    with pytest.raises(ValueError, match="time"):
        path.sample(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3))


def test_float32_endpoints_stay_finite():
    t = torch.tensor([1 - 2**-24, 1 - 2**-20, 1.0], dtype=torch.float32)
    c = VPScheduler()(t)
    assert torch.all(c.sigma_t[:2] > 0) and torch.isfinite(c.d_sigma_t[:2]).all()
    ref = VPScheduler()(t.double())
    assert torch.allclose(c.sigma_t.double(), ref.sigma_t, rtol=1e-3)  # no cancellation in 1 - alpha^2
    assert float(CosineScheduler()(torch.tensor(1.0)).sigma_t) >= 0.0


@pytest.mark.parametrize("sched", [CondOTScheduler(), CosineScheduler(), VPScheduler()], ids=["ot", "cosine", "vp"])
def test_v_parametrisation_round_trip(sched):
    path = AffineGaussianPath(sched)
    g = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn(64, 3, generator=g, dtype=torch.float64), torch.randn(64, 3, generator=g, dtype=torch.float64)
    t = torch.rand(64, generator=g, dtype=torch.float64) * 0.98 + 0.01
    ps = path.sample(x0=x0, x1=x1, t=t)
    v = path.v_target(x0, x1, t)
    torch.testing.assert_close(path.v_to_epsilon(v, ps.x_t, t), x0)
    torch.testing.assert_close(path.v_to_x1(v, ps.x_t, t), x1)
