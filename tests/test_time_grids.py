"""Time grids of fixed-step sampling (gf.sampling.time_grids): the sway formula, and solves on them for Gaussian data."""

import math

import pytest
import torch

from gf.diffusion import DiffusionModule
from gf.evaluation import SampleSpec
from gf.module import GuidedFlowModule
from gf.nets import MLPVelocityNet
from gf.paths import CondOTScheduler, CosineDiffusionScheduler, CosineScheduler, VPScheduler
from gf.sampling.time_grids import SNRMatchedGrid, SwayGrid, UniformGrid, parse_time_grid, time_grid_label
from tests.gaussian import GaussianOracle, assert_matches_gaussian, reference_gaussian, start_noise

pytestmark = pytest.mark.filterwarnings("ignore:cannot record constructor arguments")


@pytest.mark.parametrize("spec", ["uniform", "sway:-1", "sway:-0.5", "sway:0", "sway:0.7", "sway:1", "snr-cosine:200",
                                  "snr-cosine:50"])
@pytest.mark.parametrize("steps", [1, 2, 7, 32])
@pytest.mark.parametrize("sched", [CondOTScheduler(), CosineScheduler(), VPScheduler()], ids=["ot", "cs", "vp"])
def test_grids_run_from_zero_to_one_and_increase(spec, steps, sched):
    t = parse_time_grid(spec).grid(steps, dtype=torch.float64, scheduler=sched)
    assert t.shape == (steps + 1,) and t[0] == 0.0 and t[-1] == 1.0
    assert bool((t[1:] > t[:-1]).all())


@pytest.mark.parametrize("s", [-1.0, -0.3, 0.5, 1.0])
def test_sway_is_f5_tts_formula(s):
    u = torch.linspace(0, 1, 9, dtype=torch.float64)
    expected = u + s * (torch.cos(math.pi / 2 * u) - 1 + u)
    torch.testing.assert_close(SwayGrid(s).grid(8, dtype=torch.float64), expected)
    if s < 0:  # more of the steps near the noise end: the first step is shorter than uniform's
        assert SwayGrid(s).grid(8)[1] < UniformGrid().grid(8)[1]
    torch.testing.assert_close(SwayGrid(0.0).grid(8, dtype=torch.float64), u)


@pytest.mark.parametrize("text, label", [("uniform", "uniform"), (None, "uniform"), ("sway", "sway:-1"),
                                         ("SWAY:-1.0", "sway:-1"), ("sway:0.25", "sway:0.25"),
                                         ("snr-cosine", "snr-cosine:200"), ("snr-cosine:50", "snr-cosine:50"),
                                         ("sway:-0", "sway:0"), ("sway:0.123456789", "sway:0.123456789")])
def test_labels_are_canonical_and_parse_back(text, label):
    assert time_grid_label(text) == label
    assert parse_time_grid(label) == parse_time_grid(text)


@pytest.mark.parametrize("bad, match", [("sway:-1.5", r"\[-1, 1\]"), ("sway:1.01", r"\[-1, 1\]"),
                                        ("sway:x", "a number"), ("linear", "expected 'uniform', 'sway:S'"),
                                        ("uniform:2", "expected 'uniform', 'sway:S'"), ("sway:nan", r"\[-1, 1\]"),
                                        ("snr-cosine:0", "T >= 1"), ("snr-cosine:2.5", "an integer")])
def test_bad_grids_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        parse_time_grid(bad)


@pytest.mark.parametrize("solver, steps, nfe", [("euler", 12, 12), ("midpoint", 6, 12), ("rk4", 3, 12),
                                                ("ancestral", 12, 12), ("sde", 12, 12)])
def test_a_solve_visits_the_grid_and_counts_nfe(solver, steps, nfe):
    torch.manual_seed(0)
    module = GuidedFlowModule(MLPVelocityNet(dim=3, num_classes=2, width=8, depth=1), data_shape=[3])
    spec = SampleSpec(solver=solver, steps=steps, time_grid="sway:-1", guidance=2.0)
    sol = module.sample(cond=torch.tensor([0, 1]), spec=spec, return_solution=True, return_trajectory=True,
                        generator=torch.Generator().manual_seed(0))
    assert sol.nfe == nfe
    torch.testing.assert_close(sol.t, SwayGrid(-1).grid(steps), rtol=0, atol=1e-6)
    uniform = module.sample(cond=torch.tensor([0, 1]), spec=spec.replace(time_grid="uniform"), return_solution=True,
                            return_trajectory=True,
                            generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(uniform.t, UniformGrid().grid(steps), rtol=0, atol=1e-6)
    assert not torch.allclose(sol.x, uniform.x)


@pytest.mark.parametrize("grid, solver", [("sway:-1", "euler"), ("snr-cosine:1000", "euler"),
                                          ("snr-cosine:1000", "ancestral")])
@pytest.mark.parametrize("sched", [CondOTScheduler(), CosineScheduler()], ids=["ot", "cosine"])
def test_grids_converge_to_the_gaussian_as_steps_grow(sched, grid, solver):
    mu, sigma = reference_gaussian(seed=7)
    module = GuidedFlowModule(GaussianOracle(sched, mu, sigma), scheduler=sched, data_shape=[3]).double()
    x0 = start_noise(sched, mu, sigma, 20000, seed=8)
    errors = []
    for steps in (4, 16, 64, 256):
        x = module.sample(x0=x0, cond=None, guidance=0.0, spec=SampleSpec(solver=solver, steps=steps, time_grid=grid),
                          generator=torch.Generator().manual_seed(9))
        errors.append(float(torch.linalg.norm(torch.cov(x.T) - sigma) + torch.linalg.norm(x.mean(0) - mu)))
    assert errors[0] > errors[1] > errors[2] > errors[3]
    assert_matches_gaussian(x, mu, sigma)


def test_the_module_default_travels_in_its_spec_and_a_discrete_ddpm_refuses_a_sway():
    module = GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=2, width=8, depth=1), sampling={"time_grid": "sway"})
    assert module.default_spec().time_grid == "sway:-1"
    assert module.hparams.sampling == {"time_grid": "sway"}
    with pytest.raises(ValueError, match="GuidedFlowModule sampling.time_grid: "):
        GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=2, width=8, depth=1), sampling={"time_grid": "sway:5"})
    ddpm = DiffusionModule(MLPVelocityNet(dim=2, num_classes=2, width=8, depth=1),
                           scheduler=CosineDiffusionScheduler(num_timesteps=50), data_shape=[2])
    with pytest.raises(ValueError, match="trained knots"):
        ddpm.sample(cond=torch.tensor([0]), spec=SampleSpec(solver="ddim", steps=5, time_grid="sway:-1"))
    # an adaptive solver chooses its own times: the grid is not one of its fields
    assert "time_grid" not in SampleSpec(solver="dopri5", time_grid="sway:-1").fields()


@pytest.mark.parametrize("steps", [1, 3, 10, 200])
def test_snr_grid_puts_a_ddpm_knots_at_equal_snr(steps):
    """On FM-OT alpha/sigma = t / (1 - t), so the knot of ratio r sits at t = r / (1 + r); on FM-CS at 2 atan(r) / pi."""
    ddpm = CosineDiffusionScheduler(200)
    c = ddpm(ddpm.grid(steps, dtype=torch.float64)[1:-1])
    r = c.alpha_t / c.sigma_t
    grid = SNRMatchedGrid(200)
    ot = grid.grid(steps, dtype=torch.float64, scheduler=CondOTScheduler())
    torch.testing.assert_close(ot[1:-1], r / (1 + r), rtol=0, atol=1e-12)
    cs = grid.grid(steps, dtype=torch.float64, scheduler=CosineScheduler())
    torch.testing.assert_close(cs[1:-1], 2 * torch.atan(r) / math.pi, rtol=0, atol=1e-12)
    assert ot[0] == cs[0] == 0.0 and ot[-1] == cs[-1] == 1.0


def test_snr_grid_needs_a_continuous_path_and_steps_within_its_knots():
    with pytest.raises(ValueError, match="pass the model's scheduler"):
        SNRMatchedGrid().grid(10)
    with pytest.raises(ValueError, match="discrete-time DDPM"):
        SNRMatchedGrid().grid(10, scheduler=CosineDiffusionScheduler(200))
    with pytest.raises(ValueError, match="give 1..50 steps"):
        SNRMatchedGrid(50).grid(51, scheduler=CondOTScheduler())


@pytest.mark.parametrize("flow_solver, ddpm_solver", [("ancestral", "ddpm"), ("euler", "ddim")])
@pytest.mark.parametrize("steps", [5, 10])
def test_a_flow_on_the_snr_grid_samples_as_the_ddpm(flow_solver, ddpm_solver, steps):
    """The same data prediction (the exact one of a Gaussian) on FM-OT and on a 200-step cosine DDPM: on the DDPM's
    knots at equal SNR, the flow's ancestral steps are DDPM's and its Euler steps DDIM's, for the same noise (the
    DDPM starts at alpha_bar ~ 6e-8 instead of 0: the only difference)."""
    mu, sigma = reference_gaussian(seed=3)
    ddpm_sched, ot = CosineDiffusionScheduler(200), CondOTScheduler()
    ddpm = DiffusionModule(GaussianOracle(ddpm_sched, mu, sigma, predict="epsilon"), scheduler=ddpm_sched,
                           prediction="epsilon", data_shape=[3], sampling={"clip_x1": None}).double()
    flow = GuidedFlowModule(GaussianOracle(ot, mu, sigma), scheduler=ot, data_shape=[3]).double()
    x0 = torch.randn(256, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    spec = SampleSpec(solver=ddpm_solver, steps=steps, guidance=0.0, temperature=0.5)
    want = ddpm.sample(x0=x0, spec=spec, generator=torch.Generator().manual_seed(5))
    fspec = spec.replace(solver=flow_solver, time_grid="snr-cosine:200")
    got = flow.sample(x0=x0, spec=fspec, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(got, want, rtol=0, atol=2e-3)
    # ... and not on the uniform grid: there it is another sampler, 10x or more further off
    uniform = flow.sample(x0=x0, spec=fspec.replace(time_grid="uniform"), generator=torch.Generator().manual_seed(5))
    assert (uniform - want).abs().max() > 10 * (got - want).abs().max()
