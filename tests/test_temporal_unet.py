"""The temporal U-Net of Diffuser / Decision Diffuser: shapes, size, condition handling, errors."""

from __future__ import annotations

import pytest
import torch

from gf.nets import TemporalUNet


@pytest.mark.parametrize("horizon,dim,mults,d", [(64, 8, (1, 2, 4), 11), (32, 8, (1, 4), 17), (8, 8, (1,), 3)])
def test_shape(horizon, dim, mults, d):
    net = TemporalUNet(d, horizon, dim, mults)
    x = torch.randn(3, horizon, d)
    assert net(torch.rand(3), x, torch.rand(3, 1)).shape == x.shape
    assert net(0.5, x, None).shape == x.shape  # scalar time, null condition


def test_decision_diffuser_size():
    """Decision Diffuser's hopper net (dim 128, mults 1,4,8, state dim 11) has 59.7M parameters."""
    net = TemporalUNet(11, 64, 128, (1, 4, 8))
    assert sum(p.numel() for p in net.parameters()) == pytest.approx(59.73e6, rel=1e-3)


def test_null_mask_uses_the_learned_null_embedding():
    torch.manual_seed(0)
    net = TemporalUNet(4, 8, 8, (1, 2))
    with torch.no_grad():
        net.cond_emb.null.normal_()
    x, t = torch.randn(2, 8, 4), torch.rand(2)
    cond = torch.tensor([[0.3], [0.9]])
    null = net(t, x, None)
    mixed = net(t, x, cond, null_mask=torch.tensor([True, False]))
    assert torch.allclose(mixed[0], null[0], atol=1e-6)
    assert not torch.allclose(mixed[1], null[1], atol=1e-4)
    # the null embedding is learned, not the zero vector Decision Diffuser's mask multiplies in
    zero_cond = net(t, x, torch.zeros(2, 1))
    assert not torch.allclose(zero_cond, null, atol=1e-4)


def test_errors():
    with pytest.raises(ValueError, match="divisible"):
        TemporalUNet(11, 30, 8, (1, 2, 4))
    net = TemporalUNet(11, 16, 8, (1, 2))
    with pytest.raises(ValueError, match=r"\(B, 16, 11\)"):
        net(0.5, torch.randn(2, 16, 10), None)
    with pytest.raises(ValueError, match="1 features"):
        net(0.5, torch.randn(2, 16, 11), torch.randn(2, 3))


def test_records_init_args_and_deepcopies():
    import copy

    net = TemporalUNet(11, 16, 8, (1, 2))
    assert net.init_args["transition_dim"] == 11 and net.init_args["dim_mults"] == (1, 2)
    twin = copy.deepcopy(net)
    assert twin.init_args == net.init_args
