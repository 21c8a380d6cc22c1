"""The sampler against the exact answer for Gaussian data (flows and the diffusion baseline)."""

import pytest
import torch

from gf.diffusion import DiffusionModule
from gf.module import GuidedFlowModule
from gf.paths import CondOTScheduler, CosineScheduler, VPScheduler
from gf.sampling.ode import odeint
from tests.gaussian import GaussianOracle, assert_matches_gaussian, reference_gaussian, start_noise

N = 20000
pytestmark = pytest.mark.filterwarnings("ignore:cannot record constructor arguments")


@pytest.mark.parametrize("sched", [CondOTScheduler(), CosineScheduler(), VPScheduler()], ids=["ot", "cosine", "vp"])
def test_midpoint_reproduces_gaussian(sched):
    mu, sigma = reference_gaussian()
    oracle = GaussianOracle(sched, mu, sigma)
    x0 = start_noise(sched, mu, sigma, N)
    sol = odeint(lambda t, x: oracle(t, x), x0, method="midpoint", steps=100)
    assert sol.nfe == 200
    assert_matches_gaussian(sol.x, mu, sigma)


@pytest.mark.parametrize("sched", [CondOTScheduler(), VPScheduler()], ids=["ot", "vp"])
def test_flow_module_sample_with_oracle(sched):
    mu, sigma = reference_gaussian(seed=3)
    module = GuidedFlowModule(GaussianOracle(sched, mu, sigma), scheduler=sched, data_shape=[3]).double()
    x0 = start_noise(sched, mu, sigma, N, seed=4)
    x = module.sample(x0=x0, cond=None, guidance=0.0, steps=50, solver="rk4")
    assert module.last_nfe == 200
    assert_matches_gaussian(x, mu, sigma)


@pytest.mark.parametrize("prediction", ["epsilon", "v"])
@pytest.mark.parametrize("solver,steps", [("ddim", 200), ("ddpm", 500), ("midpoint", 100)])
def test_diffusion_samplers_reproduce_gaussian(solver, steps, prediction):
    sched = VPScheduler()
    mu, sigma = reference_gaussian(seed=5)
    module = DiffusionModule(GaussianOracle(sched, mu, sigma, predict=prediction), data_shape=[3],
                             prediction=prediction).double()
    x0 = start_noise(sched, mu, sigma, N, seed=6)
    g = torch.Generator().manual_seed(7)
    x = module.sample(x0=x0, cond=None, guidance=0.0, steps=steps, solver=solver, generator=g)
    assert module.last_nfe == (2 * steps if solver == "midpoint" else steps)
    assert_matches_gaussian(x, mu, sigma)


def test_ddpm_low_temperature_shrinks_spread():
    sched = VPScheduler()
    mu, sigma = reference_gaussian(seed=8)
    net = GaussianOracle(sched, mu, sigma, predict="epsilon")
    x0 = start_noise(sched, mu, sigma, 4000, seed=9)
    full = DiffusionModule(net, data_shape=[3], sampling={"temperature": 1.0}).double()
    cold = DiffusionModule(net, data_shape=[3], sampling={"temperature": 0.5}).double()
    xs = [m.sample(x0=x0, steps=200, generator=torch.Generator().manual_seed(0)) for m in (full, cold)]
    assert torch.trace(torch.cov(xs[1].T)) < 0.9 * torch.trace(torch.cov(xs[0].T))
