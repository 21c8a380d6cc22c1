"""The regressor under the flow's API (gf.training.regression, gf.sampling.regress): its loss against one written by
hand, what it learns (the conditional means, worked out from the data), its sampler (1 NFE, noise ignored, CFG,
known coordinates) and its default sampling."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from gf.module import GuidedFlowModule
from gf.nets.mlp import MLPVelocityNet
from gf.sampling import Known, SampleSpec
from gf.training.regression import RegressionObjective


class _Table(nn.Module):
    """u(t, x | y) = A[y] + B x + c t (row A[K] is the null): linear, so answers can be written by hand."""

    def __init__(self, k: int = 2, d: int = 3) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.A = nn.Parameter(torch.randn(k + 1, d, generator=g))
        self.B = nn.Parameter(torch.randn(d, d, generator=g))
        self.c = nn.Parameter(torch.randn(d, generator=g))
        self.k = k

    def forward(self, t, x, cond=None, null_mask=None):
        b = x.shape[0]
        y = torch.full((b,), self.k, dtype=torch.long) if cond is None else cond.clone()
        if null_mask is not None:
            y = torch.where(null_mask, torch.full_like(y, self.k), y)
        t = torch.as_tensor(t, dtype=x.dtype).expand(b)
        return self.A[y] + x @ self.B.T + t[:, None] * self.c


def _module(net, p_uncond=0.0, **kw):
    return GuidedFlowModule(net=net, p_uncond=p_uncond, objective=RegressionObjective(), data_shape=(3,), **kw)


def test_loss_is_the_squared_error_of_the_prediction_at_zero():
    net = _Table()
    m = _module(net)
    x1 = torch.tensor([[1.0, 2.0, 3.0], [0.0, -1.0, 0.5]])
    y = torch.tensor([0, 1])
    want = ((net.A[y] - x1) ** 2).mean()  # t = 0, x = 0: u = A[y]
    torch.testing.assert_close(m.loss(x1, y), want)
    mask = torch.tensor([[True, False, False], [True, True, True]])
    want_masked = ((net.A[y] - x1) ** 2)[mask].mean()
    torch.testing.assert_close(m.loss(x1, y, loss_mask=mask), want_masked)


def test_dropout_trains_the_null_row_on_every_sample():
    net = _Table()
    m = _module(net, p_uncond=1.0)
    x1 = torch.tensor([[1.0, 2.0, 3.0], [0.0, -1.0, 0.5]])
    torch.testing.assert_close(m.loss(x1, torch.tensor([0, 1])), ((net.A[2] - x1) ** 2).mean())


def test_known_coordinates_are_set_in_the_input_and_left_out_of_the_loss():
    net = _Table()
    m = _module(net)
    x1 = torch.tensor([[1.0, 2.0, 3.0]])
    mask = torch.tensor([[True, False, False]])
    known = Known(mask, torch.tensor([[5.0, 0.0, 0.0]]))
    x = torch.tensor([[5.0, 0.0, 0.0]])
    pred = net.A[[0]] + x @ net.B.T
    want = ((pred - x1) ** 2)[~mask].mean()
    torch.testing.assert_close(m.loss(x1, torch.tensor([0]), known=known), want)


def test_sampler_is_one_guided_evaluation_at_zero_that_ignores_the_noise():
    net = _Table()
    m = _module(net)
    assert m.default_spec().solver == "regress" and m.default_spec().steps == 1
    y = torch.tensor([0, 1, 0])
    a = m.sample(cond=y, x0=torch.randn(3, 3))
    b = m.sample(cond=y, x0=10 * torch.randn(3, 3))
    torch.testing.assert_close(a, net.A[y].detach())
    torch.testing.assert_close(a, b)
    assert m.last_nfe == 1
    g = m.sample(cond=y, guidance=2.0)
    torch.testing.assert_close(g, (2 * net.A[y] - net.A[2]).detach(), rtol=1e-5, atol=1e-6)
    assert m.last_nfe == 1
    known = Known(torch.tensor([[False, True, False]]).expand(3, 3), torch.full((3, 3), 7.0))
    k = m.sample(cond=y, known=known)
    assert torch.all(k[:, 1] == 7.0)
    x = torch.zeros(3, 3)
    x[:, 1] = 7.0
    torch.testing.assert_close(k[:, 0], (net.A[y] + x @ net.B.T)[:, 0].detach())


def test_it_learns_the_conditional_means():
    """Two classes with means (1, -1) and (-2, 0.5), unit noise: the trained regressor predicts the class means and,
    for the null condition, the mixture's mean (equal classes: (-0.5, -0.25))."""
    torch.manual_seed(0)
    net = MLPVelocityNet(dim=2, num_classes=2, width=64, depth=2)
    m = GuidedFlowModule(net=net, p_uncond=0.3, objective=RegressionObjective(), data_shape=(2,))
    means = torch.tensor([[1.0, -1.0], [-2.0, 0.5]])
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, [400], gamma=0.1)
    for _ in range(600):
        y = torch.randint(0, 2, (512,), generator=g)
        x1 = means[y] + 0.5 * torch.randn(512, 2, generator=g)
        loss = m.loss(x1, y, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    out = m.sample(cond=torch.tensor([0, 1]))
    torch.testing.assert_close(out, means, atol=0.05, rtol=0)
    null = m.sample(cond=torch.tensor([0, 1]), guidance=0.0)
    torch.testing.assert_close(null, means.mean(0).expand(2, 2), atol=0.08, rtol=0)


def test_the_sampler_ignores_steps_and_counts_one():
    m = _module(_Table())
    m.sample(cond=torch.tensor([0]), spec=SampleSpec(solver="regress", steps=8))
    assert m.last_nfe == 1


def test_a_regressor_refuses_other_samplers_and_other_models_refuse_regress():
    m = _module(_Table())
    with pytest.raises(ValueError, match="solver 'euler' cannot sample.*RegressionObjective.*samples with solver regress"):
        m.sample(cond=torch.tensor([0]), solver="euler")
    flow = GuidedFlowModule(net=_Table(), p_uncond=0.0, data_shape=(3,))
    with pytest.raises(ValueError, match="solver 'regress' samples models trained with RegressionObjective.*CFM loss"):
        flow.sample(cond=torch.tensor([0]), solver="regress")


def test_a_regressor_config_that_names_another_sampler_is_refused_when_built():
    with pytest.raises(ValueError, match="sampling.solver: solver 'euler' cannot sample"):
        _module(_Table(), sampling={"solver": "euler", "steps": 4})
