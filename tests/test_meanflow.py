"""MeanFlow (gf.training.meanflow, gf.sampling.jump): the identity and its JVP against answers derived by hand, the
loss against a hand-written one, the jump sampler's NFE and exactness, two-time nets, checks and checkpoints."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from gf.module import GuidedFlowModule
from gf.nets.base import VelocityNet
from gf.nets.mlp import MLPVelocityNet
from gf.nets.temporal_unet import TemporalUNet
from gf.nets.unet import ADMUNet
from gf.nets.voicebox import VoiceboxNet
from gf.training.meanflow import MeanFlowObjective, time_derivative


# --- the identity, in gf's time direction (t = 0 noise, t = 1 data) -------------------------------------------

def _gaussian_flow(s: float):
    """FM-OT from N(0, 1) to N(0, s^2) in 1-D: the marginal flow is x_t = x_0 std(t), std(t) = sqrt((1-t)^2 + s^2 t^2);
    its velocity v(x, t) = x std'(t) / std(t) and its average velocity u(x, t, r) = x (std(r) / std(t) - 1) / (r - t)."""
    def std(t):
        return torch.sqrt((1 - t) ** 2 + s * s * t * t)

    def dstd(t):
        return (-(1 - t) + s * s * t) / std(t)

    def v(x, t):
        return x * dstd(t) / std(t)

    def u(x, t, r):
        return x * (std(r) / std(t) - 1) / (r - t)

    return v, u


@pytest.mark.parametrize("mode", ["func", "fd"])
def test_identity_holds_for_a_known_average_velocity(mode):
    """u = v + (r - t) du/dt (the MeanFlow identity with gf's times) for the exact average velocity of a Gaussian
    flow, with du/dt from time_derivative along (v, 1, 0)."""
    v, u = _gaussian_flow(0.3)
    x = torch.linspace(-2, 2, 9, dtype=torch.float64)
    t = torch.full_like(x, 0.2)
    r = torch.full_like(x, 0.7)
    vx = v(x, t)
    out, dudt = time_derivative(u, x, t, r, vx, mode=mode, eps=1e-5)
    torch.testing.assert_close(out, u(x, t, r))
    torch.testing.assert_close(vx + (r - t) * dudt, u(x, t, r), rtol=1e-6, atol=1e-8)
    # the wrong sign (their time direction used as is) does not hold
    assert not torch.allclose(vx - (r - t) * dudt, u(x, t, r), atol=1e-3)


def test_jvp_matches_a_derivative_written_by_hand_and_the_finite_difference():
    """f = x t^2 + r sin(x): d/dt f along (v, 1, 0) = v (t^2 + r cos x) + 2 x t; func and fd agree with it."""
    g = torch.Generator().manual_seed(0)
    x, v = torch.randn(5, 3, generator=g, dtype=torch.float64), torch.randn(5, 3, generator=g, dtype=torch.float64)
    t, r = torch.rand(5, generator=g, dtype=torch.float64), torch.rand(5, generator=g, dtype=torch.float64)

    def f(x, t, r):
        return x * t[:, None] ** 2 + r[:, None] * torch.sin(x)

    want = v * (t[:, None] ** 2 + r[:, None] * torch.cos(x)) + 2 * x * t[:, None]
    for mode in ("func", "fd"):
        _, got = time_derivative(f, x, t, r, v, mode=mode, eps=1e-5)
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("make,shape,cond", [
    (lambda: MLPVelocityNet(2, 3, 32, 2, two_time=True), (4, 2), torch.tensor([0, 1, 2, 0])),
    (lambda: TemporalUNet(5, horizon=8, dim=8, dim_mults=(1, 2), two_time=True), (4, 8, 5), torch.rand(4, 1)),
    (lambda: ADMUNet(image_size=8, in_channels=1, model_channels=16, num_res_blocks=1, channel_mult=(1, 2),
                     attention_resolutions=(4,), num_head_channels=8, num_classes=3, two_time=True),
     (4, 1, 8, 8), torch.tensor([0, 1, 2, 0])),
    (lambda: VoiceboxNet(n_mels=4, num_phones=5, d_model=16, num_layers=2, num_heads=2, conv_pos_groups=4,
                         conv_pos_kernel=3, two_time=True), (4, 6, 4), "phones"),
], ids=["mlp", "temporal_unet", "adm_unet", "voicebox"])
def test_func_jvp_equals_finite_difference_on_the_nets(make, shape, cond):
    """The forward-mode JVP through gf's nets (float64; attention on its math kernel, the fused ones have no forward
    derivative) equals a central finite difference with a small step."""
    torch.manual_seed(0)
    net = make().double().eval()
    for p in net.parameters():  # the interval embedding (and ADM's output layer) start at zero
        nn.init.normal_(p, std=0.3)
    if cond == "phones":
        cond = {"phones": torch.randint(0, 5, (4, 6)), "frame_mask": torch.ones(4, 6, dtype=torch.bool)}
    elif cond.is_floating_point():
        cond = cond.double()
    x, v = torch.randn(shape, dtype=torch.float64), torch.randn(shape, dtype=torch.float64)
    t = torch.tensor([0.1, 0.3, 0.5, 0.7], dtype=torch.float64)
    r = t + 0.2

    def f(x, tt, rr):
        return net(tt, x, cond, r=rr)

    u1, d1 = time_derivative(f, x, t, r, v, mode="func")
    # the time features are sinusoids of 1000 t: a difference needs a tiny step (float64) to see the derivative
    u2, d2 = time_derivative(f, x, t, r, v, mode="fd", eps=1e-7)
    torch.testing.assert_close(u1, u2)
    torch.testing.assert_close(d1, d2, rtol=1e-4, atol=1e-6)


# --- the loss ---------------------------------------------------------------------------------------------------

def _module(**objective):
    torch.manual_seed(0)
    net = MLPVelocityNet(2, 3, 32, 2, two_time=True)
    for p in net.interval_emb.parameters():
        nn.init.normal_(p, std=0.2)
    return GuidedFlowModule(net, objective=MeanFlowObjective(**objective), data_shape=(2,), p_uncond=0.3)


def _draws(seed: int, b: int):
    """The objective's draws, in its order: two training times, the r != t flags, x0, the dropout flags."""
    g = torch.Generator().manual_seed(seed)
    a, c = torch.rand(b, generator=g), torch.rand(b, generator=g)
    keep = torch.rand(b, generator=g)
    x0 = torch.randn(b, 2, generator=g)
    null = torch.rand(b, generator=g)
    return a, c, keep, x0, null


@pytest.mark.parametrize("omega", [1.0, 2.5])
@pytest.mark.parametrize("p", [0.0, 1.0])
def test_loss_equals_one_written_by_hand(omega, p):
    m = _module(r_neq_t=0.5, omega=omega, adaptive_p=p, adaptive_c=10.0)  # c ~ e: the weight is not saturated
    b = 16
    x1, y = torch.randn(b, 2), torch.randint(0, 3, (b,))
    got = m.loss(x1, y, generator=torch.Generator().manual_seed(3))
    a, c, keep, x0, null = _draws(3, b)
    t, r = torch.minimum(a, c), torch.maximum(a, c)
    r = torch.where(keep < 0.5, r, t)
    null = null < 0.3
    xt = t[:, None] * x1 + (1 - t[:, None]) * x0  # FM-OT
    v = x1 - x0
    net = m.net
    with torch.no_grad():
        v_null = net(t, xt, None)
    vt = torch.where(null[:, None], v, omega * v + (1 - omega) * v_null)
    h = 1e-7  # d/dt u(x_t, t, r) along (vt, 1, 0), by a central difference in float64
    nd = net.double()
    with torch.no_grad():
        dd = (nd(t.double() + h, xt.double() + h * vt.double(), y, null_mask=null, r=r.double())
              - nd(t.double() - h, xt.double() - h * vt.double(), y, null_mask=null, r=r.double())) / (2 * h)
    net.float()
    u = net(t, xt, y, null_mask=null, r=r)
    target = vt + (r - t)[:, None] * dd.float()
    e = ((u - target) ** 2).mean(1)
    want = e.mean() if p == 0 else ((e + 10.0) ** -p * e).mean()
    torch.testing.assert_close(got, want, rtol=2e-4, atol=1e-6)


def test_loss_runs_under_bf16_autocast_as_bf16_mixed_training_does():
    """precision bf16-mixed (the image configs' ``auto`` on a CPU with native bf16) runs the loss under autocast: the
    net's outputs are bf16 while the path's velocity is float32; the guided target (omega != 1) and the JVP mix them."""
    m = _module(r_neq_t=0.5, omega=2.0, adaptive_p=1.0)
    x1, y = torch.randn(8, 2), torch.randint(0, 3, (8,))
    want = m.loss(x1, y, generator=torch.Generator().manual_seed(4))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = m.loss(x1, y, generator=torch.Generator().manual_seed(4))
    assert got.dtype == torch.float32 and torch.isfinite(got)
    torch.testing.assert_close(got, want, rtol=0.05, atol=0.02)  # bf16 keeps 8 bits of mantissa
    got.backward()
    assert m.net.inp.weight.grad.abs().sum() > 0


def test_func_jvp_of_the_adm_unet_runs_in_float32_under_bf16_autocast():
    """bf16-mixed MeanFlow training on the image net: the JVP of the U-Net under autocast met float32 inputs with
    bf16 weights in its convolutions; the JVP now runs with autocast off and equals the float32 one."""
    torch.manual_seed(0)
    net = ADMUNet(image_size=32, in_channels=1, model_channels=16, num_res_blocks=1, channel_mult=(1, 2, 4),
                  attention_resolutions=(8,), num_head_channels=32, num_classes=10, two_time=True)
    x, v, y = torch.randn(2, 1, 32, 32), torch.randn(2, 1, 32, 32), torch.tensor([3, 7])
    t, r = torch.tensor([0.2, 0.6]), torch.tensor([0.5, 0.9])

    def f(x, tt, rr):
        return net(tt, x, y, r=rr)

    want = time_derivative(f, x, t, r, v)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = time_derivative(f, x, t, r, v)
    for g, w in zip(got, want):
        assert g.dtype == torch.float32
        torch.testing.assert_close(g, w)


def test_zero_interval_is_the_cfm_loss_and_gradients_flow():
    """r_neq_t = 0, omega = 1, p = 0: every sample has r = t, the target is dx_t, and the loss is the CFM loss of
    the net's instantaneous velocity; its gradient reaches the net."""
    m = _module(r_neq_t=0.0, adaptive_p=0.0)
    b = 12
    x1, y = torch.randn(b, 2), torch.randint(0, 3, (b,))
    got = m.loss(x1, y, generator=torch.Generator().manual_seed(5))
    a, c, _, x0, null = _draws(5, b)
    t = torch.minimum(a, c)
    xt = t[:, None] * x1 + (1 - t[:, None]) * x0
    want = ((m.net(t, xt, y, null_mask=null < 0.3) - (x1 - x0)) ** 2).mean()
    torch.testing.assert_close(got, want)
    got.backward()
    assert m.net.inp.weight.grad.abs().sum() > 0


def test_known_coordinates_are_held_and_left_out():
    """A known coordinate sits at its value in x_t and its error is left out: a net far off there gives the same
    loss; changing the free coordinate's data changes it."""
    m = _module(r_neq_t=1.0, adaptive_p=0.0)
    b = 8
    x1, y = torch.randn(b, 2), torch.randint(0, 3, (b,))
    mask = torch.tensor([True, False])
    base = m.loss(x1, y, generator=torch.Generator().manual_seed(1), known=(mask, x1))
    bumped = x1.clone()
    bumped[:, 1] += 1.0
    assert not torch.allclose(base, m.loss(bumped, y, generator=torch.Generator().manual_seed(1), known=(mask, bumped)))
    # the loss ignores the known coordinate's error: a net whose output there is huge gives the same loss
    class Big(nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner
            self.two_time = True

        def forward(self, t, x, cond=None, null_mask=None, r=None):
            out = self.inner(t, x, cond, null_mask=null_mask, r=r)
            return torch.cat([out[:, :1] + 1e3, out[:, 1:]], 1)

    inner = m.net
    m2 = GuidedFlowModule(Big(inner), objective=MeanFlowObjective(r_neq_t=1.0, adaptive_p=0.0), data_shape=(2,),
                          p_uncond=0.3)
    torch.testing.assert_close(m2.loss(x1, y, generator=torch.Generator().manual_seed(1), known=(mask, x1)), base)


# --- sampling -------------------------------------------------------------------------------------------------

class PointMass(VelocityNet):
    """The exact average velocity of FM-OT to a point mass c: u(x, t, r) = (c - x) / (1 - t) for every r (the
    trajectories are straight lines to c)."""

    condition = "class"

    def __init__(self, c: float = 2.0) -> None:
        super().__init__()
        self.c = c
        self.interval_emb = nn.Identity()  # a two-time net
        self.scale = nn.Parameter(torch.ones(()))
        self.calls = 0

    def forward(self, t, x, cond=None, null_mask=None, r=None):
        self.calls += 1
        t = self.batch_time(t, x).reshape(-1, *([1] * (x.ndim - 1)))
        return self.scale * (self.c - x) / (1 - t).clamp(min=1e-6)


@pytest.mark.parametrize("steps", [1, 2, 4])
def test_meanflow_sampler_is_exact_on_a_known_average_velocity_and_counts_nfe(steps):
    net = PointMass(2.0)
    m = GuidedFlowModule(net, data_shape=(3,), sampling={"solver": "meanflow", "steps": steps})
    y = torch.zeros(5, dtype=torch.long)
    x = m.sample(y)
    torch.testing.assert_close(x, torch.full((5, 3), 2.0))
    assert m.last_nfe == steps and m.last_forwards == steps
    net.calls = 0
    m.sample(y, guidance=2.0)  # CFG: one batched 2B forward per step, one NFE
    assert m.last_nfe == steps and m.last_forwards == steps and net.calls == steps


def test_meanflow_sampler_holds_known_coordinates_and_refuses_one_time_nets():
    m = GuidedFlowModule(PointMass(2.0), data_shape=(3,), sampling={"solver": "meanflow", "steps": 2})
    mask = torch.tensor([True, False, False])
    vals = torch.full((3,), -7.0)
    x = m.sample(torch.zeros(4, dtype=torch.long), known=(mask, vals))
    assert torch.all(x[:, 0] == -7.0) and torch.allclose(x[:, 1:], torch.full((4, 2), 2.0))
    plain = GuidedFlowModule(MLPVelocityNet(3, 2, 16, 1), data_shape=(3,))
    with pytest.raises(ValueError, match="two-time"):
        plain.sample(torch.zeros(2, dtype=torch.long), solver="meanflow", steps=1)


@pytest.mark.parametrize("scheduler", ["ot", "cosine"])
@pytest.mark.parametrize("temperature", [0.0, 0.6, 1.0])
def test_meanflow_ancestral_re_noises_on_the_path_with_the_mixed_noise(scheduler, temperature):
    """On a point mass c the data prediction x1_hat = x + (1 - t) u(x, t, 1) is c, and the noise the state implies
    is the starting noise x0; so, written by hand, the state after the first of 2 steps (t = 0.5) is
    a(0.5) c + s(0.5) (sqrt(1 - T^2) x0 + T z), z the generator's first draw, and the sample is c."""
    from gf.paths import CondOTScheduler, CosineScheduler

    sched = CondOTScheduler() if scheduler == "ot" else CosineScheduler()
    a, s = (0.5, 0.5) if scheduler == "ot" else (math.sin(math.pi / 4), math.cos(math.pi / 4))
    m = GuidedFlowModule(PointMass(2.0), scheduler=sched, data_shape=(3,))
    x0 = torch.randn(4, 3, generator=torch.Generator().manual_seed(3))
    spec = m.default_spec().replace(solver="meanflow_ancestral", steps=2, temperature=temperature)
    sol = m.sample(torch.zeros(4, dtype=torch.long), x0=x0, spec=spec, generator=torch.Generator().manual_seed(7),
                   return_trajectory=True, return_solution=True)
    z = torch.randn(4, 3, generator=torch.Generator().manual_seed(7))
    want = a * 2.0 + s * (math.sqrt(1 - temperature**2) * x0 + temperature * z)
    torch.testing.assert_close(sol.trajectory[1], want)
    torch.testing.assert_close(sol.x, torch.full((4, 3), 2.0))
    assert sol.nfe == 2 and m.last_nfe == 2 and m.last_forwards == 2


def test_meanflow_ancestral_at_zero_temperature_is_a_jump_along_u_to_one():
    """T = 0 on FM-OT: x_{i+1} = x_i + (t_{i+1} - t_i) u(x_i, t_i, 1), written here with a net whose average velocity
    depends on r (so it differs from the meanflow sampler's u(x_i, t_i, t_{i+1}))."""

    class Affine(PointMass):
        def forward(self, t, x, cond=None, null_mask=None, r=None):
            self.calls += 1
            t = self.batch_time(t, x).reshape(-1, *([1] * (x.ndim - 1)))
            r = self.batch_time(r, x).reshape(-1, *([1] * (x.ndim - 1)))
            return self.scale * (0.3 * x + t + r * r)

    m = GuidedFlowModule(Affine(), data_shape=(2,))
    x0 = torch.randn(3, 2, generator=torch.Generator().manual_seed(0))
    spec = m.default_spec().replace(solver="meanflow_ancestral", steps=3, temperature=0.0)
    got = m.sample(torch.zeros(3, dtype=torch.long), x0=x0, spec=spec)
    x = x0.clone()
    for t, s in ((0.0, 1 / 3), (1 / 3, 2 / 3), (2 / 3, 1.0)):
        x = x + (s - t) * (0.3 * x + t + 1.0)
    torch.testing.assert_close(got, x)


def test_meanflow_ancestral_holds_known_coordinates_and_checks_its_inputs():
    m = GuidedFlowModule(PointMass(2.0), data_shape=(3,))
    mask, vals = torch.tensor([True, False, False]), torch.full((3,), -7.0)
    spec = m.default_spec().replace(solver="meanflow_ancestral", steps=3, temperature=1.0)
    x = m.sample(torch.zeros(4, dtype=torch.long), known=(mask, vals), spec=spec,
                 generator=torch.Generator().manual_seed(0))
    assert torch.all(x[:, 0] == -7.0) and torch.allclose(x[:, 1:], torch.full((4, 2), 2.0))
    with pytest.raises(ValueError, match=r"temperature must be in \[0, 1\]"):
        m.sample(torch.zeros(2, dtype=torch.long), spec=spec.replace(temperature=1.5))
    plain = GuidedFlowModule(MLPVelocityNet(3, 2, 16, 1), data_shape=(3,))
    with pytest.raises(ValueError, match="two-time"):
        plain.sample(torch.zeros(2, dtype=torch.long), solver="meanflow_ancestral", steps=1)


def test_default_sampling_of_a_meanflow_model_is_one_jump_unless_the_config_says():
    m = _module()
    assert (m.sampling.solver, m.sampling.steps) == ("meanflow", 1)
    net = MLPVelocityNet(2, 3, 16, 1, two_time=True)
    m2 = GuidedFlowModule(net, objective=MeanFlowObjective(), sampling={"solver": "euler", "steps": 8})
    assert (m2.sampling.solver, m2.sampling.steps) == ("euler", 8)
    m3 = GuidedFlowModule(net, objective=MeanFlowObjective(), sampling={"steps": 2})
    assert (m3.sampling.solver, m3.sampling.steps) == ("meanflow", 2)


# --- nets and checks ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("make,shape,cond", [
    (lambda tt: MLPVelocityNet(2, 3, 16, 1, two_time=tt), (3, 2), torch.tensor([0, 1, 2])),
    (lambda tt: TemporalUNet(5, horizon=8, dim=8, dim_mults=(1, 2), two_time=tt), (3, 8, 5), torch.rand(3, 1)),
    (lambda tt: ADMUNet(image_size=8, in_channels=1, model_channels=16, num_res_blocks=1, channel_mult=(1, 2),
                        attention_resolutions=(4,), num_head_channels=8, num_classes=3, two_time=tt),
     (3, 1, 8, 8), torch.tensor([0, 1, 2])),
    (lambda tt: VoiceboxNet(n_mels=4, num_phones=5, d_model=16, num_layers=2, num_heads=2, conv_pos_groups=4,
                            conv_pos_kernel=3, two_time=tt), (3, 6, 4), "phones"),
])
def test_two_time_nets_extend_one_time_nets_without_changing_them(make, shape, cond):
    """A one-time net has the parameters and time features (1000 t) it always had and refuses r; a two-time net
    has only the interval embedding more, time features at TWO_TIME_SCALE, starts with outputs that do not depend
    on r (its interval embedding is zero) and moves with r once trained; r = None is r = t."""
    from gf.nets.embeddings import TWO_TIME_SCALE, SinusoidalTimeEmbedding

    torch.manual_seed(0)
    one, two = make(False), make(True)
    if cond == "phones":
        cond = {"phones": torch.randint(0, 5, (3, 6))}
    assert not any(k.startswith("interval_emb") for k in one.state_dict())
    assert {m.scale for m in one.modules() if isinstance(m, SinusoidalTimeEmbedding)} == {1000.0}
    assert {m.scale for m in two.modules() if isinstance(m, SinusoidalTimeEmbedding)} == {TWO_TIME_SCALE}
    extra = set(two.state_dict()) - set(one.state_dict())
    assert extra and all(k.startswith("interval_emb") for k in extra)
    for p in two.parameters():  # (ADM's output layer starts at zero)
        if not any(p is q for q in two.interval_emb.parameters()):
            nn.init.normal_(p, std=0.2)
    one.eval(), two.eval()
    x, t = torch.randn(shape), torch.full((3,), 0.3)
    base = two(t, x, cond, r=t)
    torch.testing.assert_close(two(t, x, cond, r=torch.full((3,), 0.9)), base)
    torch.testing.assert_close(two(t, x, cond), base)
    with pytest.raises(ValueError, match="two_time"):
        one(t, x, cond, r=t)
    for p in two.interval_emb.parameters():
        nn.init.normal_(p, std=0.5)
    assert not torch.allclose(two(t, x, cond, r=torch.full((3,), 0.9)), base)
    torch.testing.assert_close(two(t, x, cond, r=t), two(t, x, cond))


def test_objective_checks_name_the_fix():
    with pytest.raises(ValueError, match="two_time: true"):
        GuidedFlowModule(MLPVelocityNet(2, 3, 16, 1), objective=MeanFlowObjective())
    with pytest.raises(ValueError, match="loss_weighting"):
        GuidedFlowModule(MLPVelocityNet(2, 3, 16, 1, two_time=True), objective=MeanFlowObjective(),
                         loss_weighting="v")
    from gf.paths import CosineDiffusionScheduler
    with pytest.raises(ValueError, match="discrete"):
        GuidedFlowModule(MLPVelocityNet(2, 3, 16, 1, two_time=True), objective=MeanFlowObjective(),
                         scheduler=CosineDiffusionScheduler())
    for bad, match in (({"r_neq_t": 1.5}, "r_neq_t"), ({"omega": -1}, "omega"), ({"jvp": "autograd"}, "jvp"),
                       ({"adaptive_c": 0}, "adaptive")):
        with pytest.raises(ValueError, match=match):
            MeanFlowObjective(**bad)
    with pytest.raises(TypeError, match="TrainingObjective"):
        GuidedFlowModule(MLPVelocityNet(2, 3, 16, 1, two_time=True), objective="meanflow")


def test_checkpoint_keeps_the_objective(tmp_path):
    import lightning

    m = _module(r_neq_t=0.4, omega=1.7, adaptive_p=0.5)
    trainer = lightning.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                                enable_model_summary=False, accelerator="cpu")
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(8, 2), torch.randint(0, 3, (8,))),
                                       batch_size=8)
    trainer.fit(m, data)
    path = tmp_path / "m.ckpt"
    trainer.save_checkpoint(path)
    back = GuidedFlowModule.load_from_checkpoint(path)
    o = back.objective
    assert isinstance(o, MeanFlowObjective)
    assert (o.r_neq_t, o.omega, o.adaptive_p, o.jvp) == (0.4, 1.7, 0.5, "func")
    assert back.sampling.solver == "meanflow"
    y = torch.tensor([0, 1])
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    torch.testing.assert_close(back.sample(y, generator=g1), m.sample(y, generator=g2))


@pytest.mark.parametrize("p", [0.0, 1.0])
def test_training_logs_the_unweighted_error_beside_the_adaptive_loss(p):
    """train/meanflow_mse is the plain mean of the per-sample errors: with adaptive_p = 0 it is the loss itself; with
    p = 1 the loss mean(e / (e + c)) is below 1 and below the error (e >> c on an untrained net). A loss called
    without a Trainer logs nothing."""
    import lightning

    m = _module(r_neq_t=0.5, adaptive_p=p)
    x1, y = torch.randn(8, 2, generator=torch.Generator().manual_seed(0)), torch.randint(0, 3, (8,))
    m.loss(x1, y, generator=torch.Generator().manual_seed(1))  # no trainer: no log, no error
    logged = {}

    class Keep(lightning.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            logged.update({k: float(v) for k, v in trainer.callback_metrics.items()})

    trainer = lightning.Trainer(max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                                enable_model_summary=False, accelerator="cpu", callbacks=[Keep()])
    trainer.fit(m, torch.utils.data.DataLoader(torch.utils.data.TensorDataset(x1, y), batch_size=8))
    if p == 0.0:
        assert logged["train/meanflow_mse"] == pytest.approx(logged["train/loss"], rel=1e-6)
    else:
        assert logged["train/loss"] < 1.0 and logged["train/loss"] < logged["train/meanflow_mse"]


@pytest.mark.slow
def test_meanflow_learns_one_step_sampling_better_than_one_euler_step():
    """Data N(+-2 e1, 0.5^2 I) by class; 600 steps of MeanFlow on a two-time MLP. One Euler step of the instantaneous
    velocity u(x, 0, 0) lands near each class's mean (the path's velocity at t = 0 points at it: spread -> 0); one
    jump of u(x, 0, 1) keeps much of the data's spread, and both are centred on the class."""
    torch.manual_seed(0)
    means = torch.tensor([[2.0, 0.0], [-2.0, 0.0]])

    def batch(n):
        y = torch.randint(0, 2, (n,))
        return means[y] + 0.5 * torch.randn(n, 2), y

    m = GuidedFlowModule(MLPVelocityNet(2, 2, 64, 3, two_time=True), objective=MeanFlowObjective(r_neq_t=0.5),
                         data_shape=(2,), p_uncond=0.1)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    for _ in range(600):
        x1, y = batch(256)
        loss = m.loss(x1, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    y = torch.randint(0, 2, (1024,))

    def spread_and_bias(solver):
        x = m.sample(y, solver=solver, steps=1, generator=torch.Generator().manual_seed(1))
        d = x - means[y]
        return d.std(0).mean().item(), d.mean(0).norm().item()

    jump, jump_bias = spread_and_bias("meanflow")
    euler, euler_bias = spread_and_bias("euler")
    assert jump > 1.4 * euler and 0.2 < jump < 0.7, (jump, euler)
    assert jump_bias < 0.3 and euler_bias < 0.3
    assert math.isfinite(loss.item())
