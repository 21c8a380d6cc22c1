"""The path samplers (ancestral/ddpm, ddim, sde) against the exact answer for Gaussian data.

For Gaussian data ``N(mu, Sigma)`` the exact marginal field is known (:class:`tests.gaussian.GaussianOracle`) and
every step of these samplers is affine in ``x`` plus scaled Gaussian noise, so the distribution of the samples is
Gaussian with a mean and covariance that follow exactly from the steps (:func:`predicted_moments`, which runs the
steps as written out in tests/path_reference.py, not gf's own). The tests check

* the implementation against that prediction (samples of ``module.sample`` have the predicted mean and covariance),
* at temperature 1, the prediction against the data: the error falls as the number of steps grows,
* at temperature < 1, the spread the prediction gives, which is smaller,
* on a VP path, that ``ancestral`` on a velocity net gives the samples of the DDPM sampler (the earlier
  implementation, written out here) for the same noise.
"""

from __future__ import annotations

import pytest
import torch

from gf.diffusion import DiffusionModule
from gf.evaluation import SampleSpec
from gf.module import GuidedFlowModule
from gf.paths import CondOTScheduler, CosineScheduler, VPScheduler
from gf.sampling.ode import Known
from gf.sampling.sde import SDE_DIFFUSIONS
from tests import path_reference as path_ref
from tests.gaussian import GaussianOracle, reference_gaussian, start_noise

pytestmark = pytest.mark.filterwarnings("ignore:cannot record constructor arguments")
SCHEDULERS = {"ot": CondOTScheduler(), "cs": CosineScheduler(), "vp": VPScheduler()}
SAMPLERS = [("ancestral", "sigma"), ("sde", "sigma"), ("sde", "sbdm"), ("sde", "constant")]


def oracle_module(name: str, seed: int = 0) -> tuple[GuidedFlowModule, torch.Tensor, torch.Tensor]:
    sched = SCHEDULERS[name]
    mu, sigma = reference_gaussian(d=3, seed=seed)
    return GuidedFlowModule(GaussianOracle(sched, mu, sigma), scheduler=sched, data_shape=[3]).double(), mu, sigma


def reference_step(spec: SampleSpec, x, d, ct: path_ref.Coeffs, cs: path_ref.Coeffs, h: float, z, last: bool):
    """One step of ``spec``'s sampler as written out in tests/path_reference.py (not gf's step)."""
    if spec.solver in ("ancestral", "ddpm"):
        return path_ref.ancestral(x, d.x1, ct, cs, spec.temperature, z, last)
    if spec.solver == "ddim":
        return path_ref.ddim(d.x1, d.eps, cs)
    if spec.solver == "sde":
        return path_ref.sde(x, d.x1, d.eps, ct, h, spec.temperature, spec.sde_diffusion, spec.sde_norm, z, last,
                       spec.sde_last_step)
    raise KeyError(spec.solver)


def coeffs(scheduler, t) -> path_ref.Coeffs:
    c = scheduler(torch.as_tensor(t, dtype=torch.float64))
    return path_ref.Coeffs(float(c.alpha_t), float(c.sigma_t), float(c.d_alpha_t), float(c.d_sigma_t))


def predicted_moments(module, spec: SampleSpec, m0: torch.Tensor, s0: torch.Tensor):
    """The exact mean and covariance after the sampler's steps, from its affine steps ``x' = M x + c + g * z`` as
    written out in tests/path_reference.py (on the model's exact predictions)."""
    d = m0.numel()
    denoise = module.denoiser(None, spec)
    grid = module.time_grid(spec, m0[None])
    basis = torch.cat([torch.zeros(1, d, dtype=m0.dtype), torch.eye(d, dtype=m0.dtype)])
    m, s = m0.clone(), s0.clone()
    for i in range(grid.numel() - 1):
        t, u = grid[i], grid[i + 1]
        ct, cu = coeffs(module.scheduler, t), coeffs(module.scheduler, u)
        last = i == grid.numel() - 2

        def run(x, noise):
            return reference_step(spec, x, denoise(t, x), ct, cu, float(u - t), noise, last)

        out = run(basis, torch.zeros_like(basis))
        c, M = out[0], (out[1:] - out[0]).T
        g = run(basis[:1], torch.ones_like(basis[:1]))[0] - c
        m = M @ m + c
        s = M @ s @ M.T + torch.diag(g**2)
    return m, s


def start_moments(name: str, mu: torch.Tensor, sigma: torch.Tensor):
    c = SCHEDULERS[name](torch.tensor(0.0, dtype=torch.float64))
    return c.alpha_t * mu, c.alpha_t**2 * sigma + c.sigma_t**2 * torch.eye(mu.numel(), dtype=torch.float64)


def rel_err(m, s, mu, sigma) -> float:
    return float(torch.linalg.norm(m - mu) / torch.linalg.norm(mu) + torch.linalg.norm(s - sigma) / torch.linalg.norm(sigma))


@pytest.mark.parametrize("path", ["ot", "cs", "vp"])
@pytest.mark.parametrize("solver,diffusion", SAMPLERS)
def test_temperature_one_converges_to_the_data_as_steps_grow(path, solver, diffusion):
    module, mu, sigma = oracle_module(path)
    m0, s0 = start_moments(path, mu, sigma)
    errs = []
    for steps in (4, 16, 64, 256):
        spec = SampleSpec(solver=solver, steps=steps, guidance=0.0, sde_diffusion=diffusion, temperature=1.0)
        errs.append(rel_err(*predicted_moments(module, spec, m0, s0), mu, sigma))
    assert all(b < a for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < 0.05, errs


@pytest.mark.parametrize("path", ["ot", "vp"])
@pytest.mark.parametrize("solver,diffusion", [("ancestral", "sigma"), ("sde", "sigma"), ("sde", "constant")])
@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_samples_have_the_predicted_moments(path, solver, diffusion, temperature):
    """``module.sample`` (noise, NFE, grid) against the exact moments of its steps; T < 1 shrinks the spread."""
    module, mu, sigma = oracle_module(path, seed=1)
    n, steps = 20000, 20
    spec = SampleSpec(solver=solver, steps=steps, guidance=0.0, sde_diffusion=diffusion, temperature=temperature)
    m_pred, s_pred = predicted_moments(module, spec, *start_moments(path, mu, sigma))
    x0 = start_noise(SCHEDULERS[path], mu, sigma, n, seed=2)
    sol = module.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(3), return_solution=True)
    assert sol.nfe == steps and module.last_nfe == steps
    x = sol.x
    se = torch.sqrt(torch.diag(s_pred) / n)
    assert torch.all((x.mean(0) - m_pred).abs() < 5 * se)
    assert torch.linalg.norm(torch.cov(x.T) - s_pred) / torch.linalg.norm(s_pred) < 0.06
    if temperature < 1:
        full = spec.replace(temperature=1.0)
        _, s_full = predicted_moments(module, full, *start_moments(path, mu, sigma))
        assert torch.trace(s_pred) < 0.9 * torch.trace(s_full)


def _reference_ddpm(module: DiffusionModule, x, grid, temperature, generator):
    """The DDPM sampler of earlier versions, written out: posterior steps from the guided eps prediction."""
    for i in range(grid.numel() - 1):
        t, s = grid[i], grid[i + 1]
        ct, cs = module.scheduler(t), module.scheduler(s)
        eps = module.net(t, x, None)
        x1 = (x - ct.sigma_t * eps) / ct.alpha_t
        a_ts = ct.alpha_t / cs.alpha_t
        var_ts = ct.sigma_t**2 - a_ts**2 * cs.sigma_t**2
        mean = (a_ts * cs.sigma_t**2 / ct.sigma_t**2) * x + (cs.alpha_t * var_ts / ct.sigma_t**2) * x1
        std = torch.sqrt(torch.clamp(var_ts * cs.sigma_t**2 / ct.sigma_t**2, min=0.0))
        x = mean + temperature * std * torch.randn(x.shape, dtype=x.dtype, generator=generator)
    return x


class EpsAsVelocity(torch.nn.Module):
    """A velocity net made of an eps net on a VP path (Lemma 1): the same model, parametrised as a flow."""

    def __init__(self, eps_net, path):
        super().__init__()
        self.eps_net, self.path = eps_net, path

    def forward(self, t, x, cond=None, null_mask=None):
        return self.path.epsilon_to_velocity(self.eps_net(t, x, cond), x, t)


@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_ancestral_on_a_vp_flow_is_the_ddpm_sampler(temperature):
    mu, sigma = reference_gaussian(seed=4)
    sched = VPScheduler()
    ddpm = DiffusionModule(GaussianOracle(sched, mu, sigma, predict="epsilon"), data_shape=[3],
                           sampling={"temperature": temperature}).double()
    x0 = start_noise(sched, mu, sigma, 64, seed=5)
    grid = torch.linspace(0, 1, 31, dtype=torch.float64)
    ref = _reference_ddpm(ddpm, x0, grid, temperature, torch.Generator().manual_seed(6))
    got = ddpm.sample(x0=x0, steps=30, solver="ddpm", guidance=0.0, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)
    flow = GuidedFlowModule(EpsAsVelocity(ddpm.net, ddpm.path), scheduler=sched, data_shape=[3]).double()
    spec = SampleSpec(solver="ancestral", steps=30, guidance=0.0, temperature=temperature)
    via_velocity = flow.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(via_velocity, ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("solver", ["ancestral", "ddim", "sde"])
def test_known_coordinates_guidance_schedules_and_nfe(solver):
    from gf.nets import MLPVelocityNet

    torch.manual_seed(0)
    net = MLPVelocityNet(dim=4, num_classes=3, width=16, depth=2)
    calls = []
    hook = net.register_forward_hook(lambda mod, args, out: calls.append(args[1].shape[0]))
    module = GuidedFlowModule(net, data_shape=[4])
    known = Known(mask=torch.tensor([True, False, True, False]), values=torch.tensor([0.5, 0.0, -1.0, 0.0]))
    cond = torch.tensor([0, 1, 2, 0, 1])
    spec = SampleSpec(solver=solver, steps=10, guidance="interval:3.0:0.3:0.7", temperature=0.7)
    traj = module.sample(cond=cond, spec=spec, known=known, return_trajectory=True, return_solution=True,
                         generator=torch.Generator().manual_seed(0))
    assert traj.nfe == 10 and traj.trajectory.shape == (11, 5, 4)
    assert torch.all(traj.trajectory[:, :, 0] == 0.5) and torch.all(traj.trajectory[:, :, 2] == -1.0)
    # the schedule guides t in [0.3, 0.7] only: there the conditional and null fields come from one 2B forward
    guided = [t for t in traj.t[:-1].tolist() if 0.3 - 1e-6 <= t <= 0.7 + 1e-6]
    assert sorted(calls) == sorted([10] * len(guided) + [5] * (10 - len(guided)))
    hook.remove()


@pytest.mark.parametrize("name", sorted(SDE_DIFFUSIONS))
def test_sde_diffusion_coefficients_are_non_negative_and_finite(name):
    t = torch.linspace(0, 1, 101, dtype=torch.float64)
    for sched in SCHEDULERS.values():
        w = SDE_DIFFUSIONS[name](1.0)(sched(t))
        assert torch.isfinite(w).all() and (w >= 0).all()


def test_stochastic_samples_depend_on_the_generator_and_temperature_zero_does_not():
    module, mu, sigma = oracle_module("ot", seed=2)
    x0 = torch.randn(8, 3, dtype=torch.float64)
    for solver in ("ancestral", "sde"):
        spec = SampleSpec(solver=solver, steps=6, guidance=0.0)
        a = module.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(0))
        b = module.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(1))
        c = module.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(0))
        assert not torch.allclose(a, b) and torch.equal(a, c)
        cold = spec.replace(temperature=0.0)
        assert torch.equal(module.sample(x0=x0, spec=cold, generator=torch.Generator().manual_seed(0)),
                           module.sample(x0=x0, spec=cold, generator=torch.Generator().manual_seed(1)))


@pytest.mark.parametrize("solver", ["euler", "midpoint", "ancestral", "ddim", "sde"])
@pytest.mark.parametrize("sched", [CondOTScheduler(), CosineScheduler()], ids=["ot", "cs"])
def test_v_prediction_on_a_path_with_alpha_0_zero_samples_as_the_flow(sched, solver):
    """A DDPM's v-prediction on FM-OT / FM-CS (alpha_0 = 0, where eps-prediction is undefined): its exact v is the
    exact velocity in another parametrisation, so every sampler, the ODE ones included, gives the flow's samples."""
    mu, sigma = reference_gaussian(seed=11)
    vnet = DiffusionModule(GaussianOracle(sched, mu, sigma, predict="v"), scheduler=sched, prediction="v",
                           data_shape=[3], sampling={"clip_x1": None}).double()
    flow = GuidedFlowModule(GaussianOracle(sched, mu, sigma), scheduler=sched, data_shape=[3]).double()
    x0 = start_noise(sched, mu, sigma, 128, seed=12)
    spec = SampleSpec(solver=solver, steps=8, guidance=0.0, temperature=0.5)
    got = vnet.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(13))
    want = flow.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(13))
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="prediction='v' is defined there"):
        DiffusionModule(GaussianOracle(sched, mu, sigma, predict="epsilon"), scheduler=sched, data_shape=[3])


@pytest.mark.parametrize("solver", ["euler", "midpoint", "ancestral", "ddim", "sde"])
@pytest.mark.parametrize("sched", [CondOTScheduler(), CosineScheduler()], ids=["ot", "cs"])
def test_x1_prediction_on_a_flow_path_samples_as_the_flow(sched, solver):
    """Data prediction on FM-OT / FM-CS: the exact E[x1 | x_t] gives the exact velocity through
    u = d_alpha x1_hat + d_sigma (x - alpha x1_hat) / sigma, so every sampler gives the velocity flow's samples."""
    mu, sigma = reference_gaussian(seed=21)
    xnet = DiffusionModule(GaussianOracle(sched, mu, sigma, predict="x1"), scheduler=sched, prediction="x1",
                           data_shape=[3], sampling={"clip_x1": None}, ode_t_max=1.0).double()
    flow = GuidedFlowModule(GaussianOracle(sched, mu, sigma), scheduler=sched, data_shape=[3]).double()
    x0 = start_noise(sched, mu, sigma, 128, seed=22)
    spec = SampleSpec(solver=solver, steps=8, guidance=0.0, temperature=0.5)
    got = xnet.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(23))
    want = flow.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(23))
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
