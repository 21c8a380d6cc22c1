"""The sampler's fast paths (bench/sampler_overhead.py): same results as the plain loop, fewer tensor ops per NFE."""

import collections

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from gf.guidance import GuidedField, guidance_batching, guided_velocity
from gf.nets import MLPVelocityNet, TemporalUNet
from gf.sampling.ode import FIXED_STEP_SOLVERS, Known, odeint


def plain_odeint(f, x0, method, steps, known=None):
    """The fixed-step loop without fast paths: reset before every evaluation and after every step."""
    grid = torch.linspace(0.0, 1.0, steps + 1)
    solver = FIXED_STEP_SOLVERS[method]

    def field(t, x):
        if known is None:
            return f(t, x)
        return torch.where(known.mask, torch.zeros(()), f(t, known.apply(x)))

    x = known.apply(x0) if known is not None else x0
    for i in range(steps):
        x = solver.step(field, grid[i], x, grid[i + 1] - grid[i])
        if known is not None:
            x = known.apply(x)
    return x


@pytest.mark.parametrize("method", sorted(FIXED_STEP_SOLVERS))
@pytest.mark.parametrize("with_known", [False, True])
def test_fast_loop_equals_plain_loop(method, with_known):
    torch.manual_seed(0)
    a = torch.randn(4, 3)
    f = lambda t, x: torch.sin(3 * t) * x @ a.T[:3, :3] - x  # noqa: E731
    x0 = torch.randn(5, 3)
    known = None
    if with_known:
        mask = torch.zeros(1, 3, dtype=torch.bool)
        mask[:, 0] = True
        known = Known(mask=mask, values=torch.randn(5, 3))
    got = odeint(f, x0, method=method, steps=7, known=known).x
    ref = plain_odeint(f, x0, method, 7, Known.of(known, x0) if known is not None else None)
    assert torch.allclose(got, ref, atol=1e-6)
    if with_known:
        assert torch.equal(got[:, 0], known.values[:, 0])


def test_known_zero_reuses_its_scalar():
    k = Known(mask=torch.tensor([True, False]), values=torch.zeros(2))
    u = torch.ones(2)
    assert torch.equal(k.zero(u), torch.tensor([0.0, 1.0]))
    z = k.__dict__["_zero"]
    k.zero(u)
    assert k.__dict__["_zero"] is z
    assert k.zero(u.double()).dtype == torch.float64  # a new dtype gets its own zero


class OpCount(TorchDispatchMode):
    VIEWS = ("aten::empty", "aten::as_strided", "aten::slice", "aten::select", "aten::view", "aten::alias",
             "aten::t", "aten::transpose", "aten::expand", "aten::detach", "aten::_reshape_alias")

    def __init__(self):
        super().__init__()
        self.ops = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not func._schema.name.startswith(self.VIEWS):
            self.ops[func._schema.name] += 1
        return func(*args, **(kwargs or {}))


class FixedOut(torch.nn.Module):
    """A net of no cost: the ops counted are the sampler's."""

    def __init__(self, out):
        super().__init__()
        self.out = out

    def forward(self, t, x, cond=None, null_mask=None):
        return self.out[: x.shape[0]]


def _ops_per_nfe(field_of, x0, known):
    counts = []
    for n in (4, 8):
        with OpCount() as c:
            odeint(field_of(), x0, method="euler", steps=n, known=known)
        counts.append(sum(c.ops.values()))
    return (counts[1] - counts[0]) / 4


def test_guided_euler_with_known_state_dispatches_few_ops():
    """One guided Euler step of a planner: cat x; lerp; solver mul + add; known: 2 wheres (7 ops, was 15)."""
    b, h, d = 2, 8, 3
    net = FixedOut(torch.randn(2 * b, h, d))
    y = torch.rand(b, 1)
    mask = torch.zeros(1, h, d, dtype=torch.bool)
    mask[:, 0] = True
    known = Known(mask=mask, values=torch.randn(b, h, d))
    x0 = torch.randn(b, h, d)
    with guidance_batching(True), torch.no_grad():
        shipped = _ops_per_nfe(lambda: (lambda t, x: guided_velocity(net, t, x, y, 1.5)), x0, known)
        field = _ops_per_nfe(lambda: GuidedField(net, y, 1.5), x0, known)
    assert shipped <= 7
    assert field <= 6


def test_guided_field_matches_guided_velocity_in_a_solve():
    torch.manual_seed(0)
    net = TemporalUNet(transition_dim=3, horizon=8, dim=8, dim_mults=(1, 2), cond_dim=1).eval()
    y = torch.rand(3, 1)
    x0 = torch.randn(3, 8, 3)
    with torch.no_grad():
        a = odeint(lambda t, x: guided_velocity(net, t, x, y, 2.0), x0, method="midpoint", steps=4).x
        b = odeint(GuidedField(net, y, 2.0), x0, method="midpoint", steps=4).x
    assert torch.allclose(a, b, atol=1e-5)


def test_null_mask_cache_is_per_size_and_never_shared_wrongly():
    net = MLPVelocityNet(dim=2, num_classes=3, width=8, depth=1).eval()
    seen = []
    orig = net.forward
    net.forward = lambda t, x, cond=None, null_mask=None: seen.append(null_mask.clone()) or orig(t, x, cond, null_mask)
    for b in (2, 3, 2):
        guided_velocity(net, torch.tensor(0.5), torch.randn(b, 2), torch.zeros(b, dtype=torch.long), 2.0, batched=True)
    for m, b in zip(seen, (2, 3, 2)):
        assert torch.equal(m, torch.arange(2 * b) >= b)
