"""Every path step and every SDE diffusion coefficient against answers written apart from the code.

The expected values come from tests/path_reference.py (the paper-level formulas on hand-written FM-OT and FM-CS
coefficients) or are pinned numbers; none is computed by gf's own steps. Each stochastic step gets a fixed noise
tensor ``z`` (``noise = lambda: z``), so its injected noise is checked exactly, at temperature 0.5.
"""

from __future__ import annotations

import math

import pytest
import torch

from gf.paths import CondOTScheduler, CosineScheduler, VPScheduler
from gf.sampling.path import DDIM, Ancestral, Denoised, EulerMaruyama, sample_path
from gf.sampling.sde import SDE_DIFFUSIONS
from tests import path_reference as ref

SCHEDULERS = {"ot": CondOTScheduler(), "cs": CosineScheduler()}
T = 0.5
N, D = 5, 3
#: (t, s) of interior steps: one from pure noise (alpha_0 = 0 on both paths) and two inside
INTERIOR = [(0.0, 0.2), (0.3, 0.45), (0.55, 0.9)]
LAST = (0.8, 1.0)
DIFFUSIONS = ["sigma", "sbdm", "constant"]
NORMS = [1.0, 0.7]


def close(got, want):
    torch.testing.assert_close(got, torch.as_tensor(want, dtype=torch.float64), rtol=1e-12, atol=1e-12)


def case(path: str, t: float, s: float, seed: int = 0):
    """Predictions ``x1``, ``eps``, a state ``x = alpha_t x1 + sigma_t eps`` consistent with them, a noise ``z``,
    the scheduler's outputs at ``t`` and ``s`` (shaped as sample_path shapes them) and the hand-written ones."""
    g = torch.Generator().manual_seed(seed)
    x1, eps, z = (torch.randn(N, D, generator=g, dtype=torch.float64) for _ in range(3))
    ht, hs = ref.PATHS[path](t), ref.PATHS[path](s)
    x = ht.alpha * x1 + ht.sigma * eps
    sched = SCHEDULERS[path]
    ct = sched(torch.full((N, 1), t, dtype=torch.float64))
    cs = sched(torch.full((N, 1), s, dtype=torch.float64))
    return dict(x=x, x1=x1, eps=eps, z=z, ct=ct, cs=cs, ht=ht, hs=hs, h=torch.tensor(s - t, dtype=torch.float64))


def run(sampler, c, last: bool):
    return sampler.step(Denoised(x1=c["x1"], eps=c["eps"]), c["x"], c["ct"], c["cs"], c["h"], last, lambda: c["z"])


@pytest.mark.parametrize("path", sorted(SCHEDULERS))
@pytest.mark.parametrize("t", [0.0, 0.2, 0.5, 0.9, 1.0])
def test_the_schedulers_are_the_hand_written_coefficients(path, t):
    c = SCHEDULERS[path](torch.tensor(t, dtype=torch.float64))
    want = ref.PATHS[path](t)
    for name in ("alpha", "sigma", "d_alpha", "d_sigma"):
        assert float(getattr(c, f"{name}_t")) == pytest.approx(getattr(want, name), abs=1e-12), name


# --- ancestral ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", sorted(SCHEDULERS))
@pytest.mark.parametrize("t,s", INTERIOR)
def test_ancestral_step_is_the_posterior_mean_plus_t_times_its_std(path, t, s):
    c = case(path, t, s)
    got = run(Ancestral(temperature=T), c, last=False)
    close(got, ref.ancestral(c["x"], c["x1"], c["ht"], c["hs"], T, c["z"], last=False))


def test_ancestral_step_by_hand_on_fm_ot():
    """Pinned on FM-OT from t = 0.5 to s = 0.75: a = 2/3, v = 1/4 - 4/9 * 1/16 = 2/9, mean = 1/6 x + 2/3 x1,
    std = sqrt(2/9 * 1/16 * 4) = sqrt(2)/6."""
    c = case("ot", 0.5, 0.75)
    want = 1 / 6 * c["x"] + 2 / 3 * c["x1"] + T * math.sqrt(2) / 6 * c["z"]
    close(run(Ancestral(temperature=T), c, last=False), want)


@pytest.mark.parametrize("path", sorted(SCHEDULERS))
def test_ancestral_from_pure_noise_forgets_the_state(path):
    """At t = 0 (alpha_0 = 0, sigma_0 = 1): a = 0, v = 1, so x_s = alpha_s x1 + T sigma_s z whatever x is."""
    c = case(path, 0.0, 0.3)
    c["x"] = c["x"] + 100.0
    close(run(Ancestral(temperature=T), c, last=False), c["hs"].alpha * c["x1"] + T * c["hs"].sigma * c["z"])


@pytest.mark.parametrize("path", sorted(SCHEDULERS))
@pytest.mark.parametrize("t,s", [LAST, (0.55, 0.9)])
def test_ancestral_last_step_is_the_posterior_mean_without_noise(path, t, s):
    c = case(path, t, s)
    close(run(Ancestral(temperature=T), c, last=True), ref.ancestral(c["x"], c["x1"], c["ht"], c["hs"], T, None, True))
    if s == 1.0:  # the mean at the data end is x1 itself
        close(run(Ancestral(temperature=T), c, last=True), c["x1"])


@pytest.mark.parametrize("path", sorted(SCHEDULERS))
def test_ancestral_at_temperature_zero_is_the_mean(path):
    c = case(path, 0.3, 0.45)
    close(run(Ancestral(temperature=0.0), c, last=False),
          ref.ancestral(c["x"], c["x1"], c["ht"], c["hs"], 0.0, c["z"], last=True))


# --- ddim -----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", sorted(SCHEDULERS))
@pytest.mark.parametrize("t,s", INTERIOR + [LAST])
def test_ddim_step_is_alpha_s_x1_plus_sigma_s_eps(path, t, s):
    c = case(path, t, s)
    close(run(DDIM(), c, last=(t, s) == LAST), ref.ddim(c["x1"], c["eps"], c["hs"]))


# --- sde ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", sorted(SCHEDULERS))
@pytest.mark.parametrize("name", DIFFUSIONS)
@pytest.mark.parametrize("norm", NORMS)
@pytest.mark.parametrize("t,s", INTERIOR)
def test_sde_step_is_euler_maruyama_with_the_drift_and_noise_at_t(path, name, norm, t, s):
    c = case(path, t, s)
    sampler = EulerMaruyama(temperature=T, sde_diffusion=name, sde_norm=norm)
    want = ref.sde(c["x"], c["x1"], c["eps"], c["ht"], s - t, T, name, norm, c["z"], last=False)
    close(run(sampler, c, last=False), want)


def test_sde_step_by_hand_on_fm_ot():
    """Pinned on FM-OT from t = 0.5 to s = 0.75 with sbdm, norm 0.7: w = 0.7 (1 - t) / t = 0.7, u = x1 - eps,
    drift = u - w eps / 0.5 = x1 - 2.4 eps, noise T sqrt(2 * 0.7 * 0.25) z."""
    c = case("ot", 0.5, 0.75)
    want = c["x"] + 0.25 * (c["x1"] - 2.4 * c["eps"]) + T * math.sqrt(0.35) * c["z"]
    close(run(EulerMaruyama(temperature=T, sde_diffusion="sbdm", sde_norm=0.7), c, last=False), want)


@pytest.mark.parametrize("path", sorted(SCHEDULERS))
@pytest.mark.parametrize("name", DIFFUSIONS)
@pytest.mark.parametrize("last_step", ["mean", "euler", "tweedie"])
def test_sde_last_step(path, name, last_step):
    """The last step injects no noise: ``mean`` is the drift step, ``euler`` the ODE's step, ``tweedie`` x1."""
    t, s = LAST
    c = case(path, t, s)
    sampler = EulerMaruyama(temperature=T, sde_diffusion=name, sde_norm=0.7, sde_last_step=last_step)
    want = ref.sde(c["x"], c["x1"], c["eps"], c["ht"], s - t, T, name, 0.7, None, last=True, last_step=last_step)
    close(run(sampler, c, last=True), want)
    by_hand = {"mean": c["x"] + (s - t) * (c["ht"].d_alpha * c["x1"] + c["ht"].d_sigma * c["eps"]
                                         - ref.diffusion(name, 0.7, c["ht"]) / c["ht"].sigma * c["eps"]),
               "euler": c["x"] + (s - t) * (c["ht"].d_alpha * c["x1"] + c["ht"].d_sigma * c["eps"]),
               "tweedie": c["x1"]}[last_step]
    close(run(sampler, c, last=True), by_hand)


@pytest.mark.parametrize("path", sorted(SCHEDULERS))
def test_sde_at_temperature_zero_is_the_drift_step(path):
    c = case(path, 0.3, 0.45)
    want = ref.sde(c["x"], c["x1"], c["eps"], c["ht"], 0.15, 0.0, "sigma", 1.0, c["z"], last=True)
    close(run(EulerMaruyama(temperature=0.0), c, last=False), want)


# --- w(t) -----------------------------------------------------------------------------------------------------------
PINNED_W = [
    # FM-OT sbdm: sigma^2 / t + sigma = (1 - t) / t
    ("ot", "sbdm", 1.0, 0.25, 3.0), ("ot", "sbdm", 1.0, 0.5, 1.0), ("ot", "sbdm", 1.0, 0.8, 0.25),
    ("ot", "sbdm", 0.7, 0.5, 0.7), ("ot", "sbdm", 0.7, 0.2, 2.8),
    ("ot", "sbdm", 1.0, 0.0, 0.0),  # alpha_0 = 0: taken as 0 (it would be infinite)
    ("ot", "sigma", 1.0, 0.25, 0.75), ("ot", "sigma", 0.7, 0.5, 0.35), ("ot", "sigma", 0.7, 0.0, 0.7),
    ("ot", "constant", 0.7, 0.3, 0.7), ("ot", "constant", 1.0, 0.9, 1.0),
    # FM-CS sbdm: (pi / 2) cot(pi t / 2)
    ("cs", "sbdm", 1.0, 0.5, math.pi / 2), ("cs", "sbdm", 1.0, 1 / 3, math.pi / 2 * math.sqrt(3)),
    ("cs", "sbdm", 0.7, 0.5, 0.7 * math.pi / 2), ("cs", "sbdm", 1.0, 0.0, 0.0),
    ("cs", "sigma", 1.0, 0.5, math.sqrt(0.5)), ("cs", "sigma", 0.7, 2 / 3, 0.35),
    # VP sbdm: d_alpha / alpha = beta(1 - t) / 2 = (0.1 + (1 - t) 19.9) / 2
    ("vp", "sbdm", 1.0, 0.3, 7.015), ("vp", "sbdm", 1.0, 0.9, 1.045),
]


@pytest.mark.parametrize("path,name,norm,t,want", PINNED_W)
def test_sde_diffusion_pinned_values(path, name, norm, t, want):
    sched = {**SCHEDULERS, "vp": VPScheduler()}[path]
    w = SDE_DIFFUSIONS[name](norm)(sched(torch.tensor([t], dtype=torch.float64)))
    assert float(w) == pytest.approx(want, rel=1e-9, abs=1e-12)


# --- a whole solve --------------------------------------------------------------------------------------------------
def _oracle(path: str, mu: float = 0.7, var: float = 0.3):
    """The exact predictions for data N(mu, var) per coordinate: E[x1 | x_t] and the eps it implies."""

    def denoise(t, x):
        c = ref.PATHS[path](float(t))
        x1 = mu + c.alpha * var / (c.alpha**2 * var + c.sigma**2) * (x - c.alpha * mu)
        return Denoised(x1=x1, eps=(x - c.alpha * x1) / c.sigma)

    return denoise


SOLVES = {
    "ancestral": (lambda: Ancestral(temperature=T),
                  lambda x, d, ct, cs, h, z, last: ref.ancestral(x, d.x1, ct, cs, T, z, last)),
    "ddim": (lambda: DDIM(), lambda x, d, ct, cs, h, z, last: ref.ddim(d.x1, d.eps, cs)),
    "sde-sigma": (lambda: EulerMaruyama(temperature=T),
                  lambda x, d, ct, cs, h, z, last: ref.sde(x, d.x1, d.eps, ct, h, T, "sigma", 1.0, z, last)),
    "sde-sbdm-euler": (lambda: EulerMaruyama(temperature=T, sde_diffusion="sbdm", sde_norm=0.7,
                                             sde_last_step="euler"),
                       lambda x, d, ct, cs, h, z, last: ref.sde(x, d.x1, d.eps, ct, h, T, "sbdm", 0.7, z, last,
                                                                "euler")),
}


@pytest.mark.parametrize("path", sorted(SCHEDULERS))
@pytest.mark.parametrize("solve", sorted(SOLVES))
def test_sample_path_is_the_hand_written_steps_in_order(path, solve):
    """sample_path over a 4-step grid against the steps written out, with the generator's draws taken in order
    (one per stochastic step, none on the last)."""
    make, step = SOLVES[solve]
    grid = [0.0, 0.25, 0.5, 0.8, 1.0]
    x0 = torch.randn(N, D, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    got = sample_path(make(), _oracle(path), SCHEDULERS[path], x0, torch.tensor(grid, dtype=torch.float64),
                      generator=torch.Generator().manual_seed(2))
    assert got.nfe == 4
    g, x = torch.Generator().manual_seed(2), x0
    for i, (t, s) in enumerate(zip(grid, grid[1:])):
        last = i == len(grid) - 2
        z = None if last or solve == "ddim" else torch.randn(N, D, generator=g, dtype=torch.float64)
        x = step(x, _oracle(path)(t, x), ref.PATHS[path](t), ref.PATHS[path](s), s - t, z, last)
    torch.testing.assert_close(got.x, x, rtol=1e-10, atol=1e-10)
