"""Discrete-time DDPM schedules (Decision Diffuser's 200-step cosine one) and sampling on their steps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gf.diffusion import DiffusionModule
from gf.nets import MLPVelocityNet
from gf.paths import (
    AffineGaussianPath,
    CosineDiffusionScheduler,
    DiscreteScheduler,
    LinearDiffusionScheduler,
    cosine_alpha_bars,
)


def decision_diffuser_betas(T: int, s: float = 0.008) -> np.ndarray:
    """Decision Diffuser's ``cosine_beta_schedule``, written out again in numpy."""
    steps = T + 1
    x = np.linspace(0, steps, steps)
    ac = np.cos(((x / steps) + s) / (1 + s) * np.pi * 0.5) ** 2
    ac = ac / ac[0]
    betas = 1 - (ac[1:] / ac[:-1])
    return np.clip(betas, a_min=0, a_max=0.999)


def test_cosine_alpha_bars_match_nichol_dhariwal():
    T = 200
    ab = cosine_alpha_bars(T).numpy()
    u = np.arange(T + 1) / T
    f = np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2
    expected = np.cumprod(np.clip(1 - f[1:] / f[:-1], 0, 0.999) * -1 + 1)
    np.testing.assert_allclose(ab, expected, rtol=1e-12)
    assert ab[-1] == pytest.approx(ab[-2] * 0.001)  # the clipped last beta
    # Decision Diffuser's code (linspace(0, T+1, T+1) / (T+1) = k / T) gives the same schedule
    np.testing.assert_allclose(ab, np.cumprod(1 - decision_diffuser_betas(T)), rtol=1e-12)


@pytest.mark.parametrize("sched", [CosineDiffusionScheduler(200), CosineDiffusionScheduler(10),
                                   LinearDiffusionScheduler(100)])
def test_knots_grid_and_training_times(sched):
    T = sched.num_timesteps
    times = sched.timesteps()
    out = sched(times)
    torch.testing.assert_close(out.alpha_t.double() ** 2, sched.alpha_bars, rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(out.alpha_t**2 + out.sigma_t**2, torch.ones(T, dtype=out.alpha_t.dtype), atol=1e-5, rtol=0)
    full = sched.grid(T).double()
    assert full[0] == 0 and full[-1] == 1 and full.numel() == T + 1
    torch.testing.assert_close(full[:-1], times.flip(0))  # every trained step, noisiest first
    one = sched.grid(1)
    assert one.tolist() == [0.0, 1.0]
    g = sched.grid(min(5, T))
    assert bool((g[1:] > g[:-1]).all())
    t = sched.train_times(1000, generator=torch.Generator().manual_seed(0)).double()
    k = (1 - t) * T - 1
    torch.testing.assert_close(k, k.round(), atol=1e-4, rtol=0)  # on the knots
    assert int(k.round().min()) == 0 and int(k.round().max()) == T - 1
    with pytest.raises(ValueError, match="1..%d" % T):
        sched.grid(T + 1)
    end = sched(torch.tensor(1.0))
    assert float(end.alpha_t) == 1.0 and float(end.sigma_t) == 0.0 and math.copysign(1, float(end.sigma_t)) == 1


def test_derivatives_match_finite_differences():
    sched = CosineDiffusionScheduler(50)
    t = torch.tensor([0.103, 0.5001, 0.871], dtype=torch.float64)  # inside intervals
    h = 1e-7
    up, dn, c = sched(t + h), sched(t - h), sched(t)
    torch.testing.assert_close(c.d_alpha_t, (up.alpha_t - dn.alpha_t) / (2 * h), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(c.d_sigma_t, (up.sigma_t - dn.sigma_t) / (2 * h), rtol=1e-4, atol=1e-6)


def test_invalid_alpha_bars():
    with pytest.raises(ValueError, match="non-increasing"):
        DiscreteScheduler([0.5, 0.9])
    with pytest.raises(ValueError, match=r"\(0, 1\)"):
        DiscreteScheduler([1.0, 0.5])


class _EpsNet(torch.nn.Module):
    """A fixed smooth 'noise prediction' of (t, x), so samplers can be compared step by step."""

    def forward(self, t, x, cond=None, null_mask=None):
        t = torch.as_tensor(t, dtype=x.dtype).reshape(-1, *([1] * (x.ndim - 1))) if torch.as_tensor(t).ndim else t
        return torch.tanh(0.7 * x + 0.3 * t)


def test_ancestral_ddpm_on_all_steps_is_decision_diffusers_p_sample_loop():
    """K = T ancestral steps at temperature 0.5 reproduce DDPM's discrete posterior (Ho et al.; DD's p_sample)."""
    T, temp = 20, 0.5
    sched = CosineDiffusionScheduler(T)
    module = DiffusionModule(MLPVelocityNet(dim=3, num_classes=2, width=8), scheduler=sched,
                             sampling={"temperature": temp}, p_uncond=0.0)
    module.net = _EpsNet()
    x_T = torch.randn(4, 3, generator=torch.Generator().manual_seed(1))
    ours = module.sample(x0=x_T, steps=T, solver="ddpm", generator=torch.Generator().manual_seed(2))

    ab = sched.alpha_bars
    ab_prev = torch.cat([torch.ones(1, dtype=ab.dtype), ab[:-1]])
    betas = 1 - ab / ab_prev
    g = torch.Generator().manual_seed(2)
    x = x_T.double()
    for k in reversed(range(T)):
        t_flow = 1 - (k + 1) / T
        eps = _EpsNet()(torch.tensor(t_flow, dtype=torch.float32), x.float()).double()
        x0_hat = torch.sqrt(1 / ab[k]) * x - torch.sqrt(1 / ab[k] - 1) * eps
        mean = (betas[k] * torch.sqrt(ab_prev[k]) / (1 - ab[k])) * x0_hat + \
               ((1 - ab_prev[k]) * torch.sqrt(1 - betas[k]) / (1 - ab[k])) * x
        var = betas[k] * (1 - ab_prev[k]) / (1 - ab[k])
        z = torch.randn(x.shape, generator=g, dtype=torch.float32).double()
        x = mean + (0.0 if k == 0 else 1.0) * temp * torch.sqrt(var) * z
    torch.testing.assert_close(ours.double(), x, rtol=1e-4, atol=1e-4)


def test_discrete_training_draws_knots():
    sched = CosineDiffusionScheduler(7)
    seen = []

    class Spy(torch.nn.Module):
        def forward(self, t, x, cond=None, null_mask=None):
            seen.append(torch.as_tensor(t).clone())
            return torch.zeros_like(x)

    module = DiffusionModule(MLPVelocityNet(dim=2, num_classes=2, width=8), scheduler=sched)
    module.net = Spy()
    module.loss(torch.randn(256, 2), None)
    k = (1 - seen[0].double()) * 7 - 1
    torch.testing.assert_close(k, k.round(), atol=1e-4, rtol=0)
    assert AffineGaussianPath(sched).scheduler is sched
