import pytest
import torch
from torch import nn

from gf.guidance import (
    from_diffusers_scale,
    from_meta_cfg_scale,
    guided_velocity,
    sample_null_mask,
    to_diffusers_scale,
    to_meta_cfg_scale,
)
from gf.module import GuidedFlowModule
from gf.nets import ClassEmbedding, MLPVelocityNet, VectorEmbedding


class CountingNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.inner = MLPVelocityNet(dim=2, num_classes=3, width=32, depth=2)
        self.batches = []

    def forward(self, t, x, cond=None, null_mask=None):
        self.batches.append(x.shape[0])
        return self.inner(t, x, cond, null_mask)


@pytest.fixture
def setup():
    torch.manual_seed(0)
    net = CountingNet()
    x, t, y = torch.randn(8, 2), torch.rand(8), torch.randint(0, 3, (8,))
    return net, x, t, y


@pytest.mark.parametrize("w", [0.5, 2.0, 3.5])
def test_batched_2b_forward_equals_two_passes(setup, w):
    net, x, t, y = setup
    out = guided_velocity(net, t, x, y, w)
    assert net.batches == [16]  # one forward of 2B
    ref = (1 - w) * net.inner(t, x, None) + w * net.inner(t, x, y)
    assert torch.allclose(out, ref, atol=1e-6)


def test_w1_is_conditional_and_w0_unconditional(setup):
    net, x, t, y = setup
    assert torch.equal(guided_velocity(net, t, x, y, 1.0), net.inner(t, x, y))
    assert torch.equal(guided_velocity(net, t, x, y, 0.0), net.inner(t, x, None))
    assert net.batches == [8, 8]


def test_per_sample_guidance_and_scalar_time(setup):
    net, x, _, y = setup
    w = torch.linspace(0, 3, 8)
    out = guided_velocity(net, torch.tensor(0.3), x, y, w)
    ref = torch.stack([guided_velocity(net.inner, torch.tensor(0.3), x[i : i + 1], y[i : i + 1], float(w[i]))[0]
                       for i in range(8)])
    assert torch.allclose(out, ref, atol=1e-5)


def test_scale_conversions_give_the_same_field(setup):
    net, x, t, y = setup
    u_c, u = net.inner(t, x, y), net.inner(t, x, None)
    s = 2.5  # diffusers: u + s (u_c - u)
    assert torch.allclose(guided_velocity(net, t, x, y, from_diffusers_scale(s)), u + s * (u_c - u), atol=1e-6)
    c = 1.5  # Meta flow_matching: (1 + c) u_c - c u
    assert torch.allclose(guided_velocity(net, t, x, y, from_meta_cfg_scale(c)), (1 + c) * u_c - c * u, atol=1e-6)
    assert to_meta_cfg_scale(from_meta_cfg_scale(c)) == c and to_diffusers_scale(from_diffusers_scale(s)) == s
    assert from_meta_cfg_scale(0.0) == 1.0  # Meta's 0 is unguided, as is our 1


def test_dropout_is_per_sample():
    g = torch.Generator().manual_seed(0)
    mask = sample_null_mask(200_000, 0.2, generator=g)
    assert abs(mask.float().mean().item() - 0.2) < 0.005
    batches = sample_null_mask(64 * 500, 0.2, generator=g).reshape(500, 64).float().mean(1)
    assert ((batches > 0) & (batches < 1)).float().mean() > 0.99  # mixed inside a batch, not all-or-none
    with pytest.raises(ValueError, match="p_uncond"):
        sample_null_mask(4, 1.5)


def test_module_loss_drops_conditions_per_sample():
    class Spy(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(2, 2)
            self.masks = []

        def forward(self, t, x, cond=None, null_mask=None):
            self.masks.append(null_mask)
            return self.lin(x)

    spy = Spy()
    m = GuidedFlowModule(spy, p_uncond=0.3)
    for _ in range(50):
        m.loss(torch.randn(256, 2), torch.zeros(256, dtype=torch.long))
    masks = torch.stack(spy.masks).float()
    assert abs(masks.mean().item() - 0.3) < 0.02
    assert masks.mean(1).std() < 0.1 and masks.mean(1).min() > 0  # each batch is mixed


def test_embeddings_use_the_learned_null():
    emb = ClassEmbedding(3, 4)
    y = torch.tensor([0, 1, 2])
    out = emb(y, null_mask=torch.tensor([False, True, False]))
    assert torch.equal(out[1], emb.table.weight[3]) and torch.equal(out[0], emb.table.weight[0])
    assert torch.equal(emb(None, batch=2), emb.table.weight[3].expand(2, 4))
    with pytest.raises(ValueError, match=r"\[0, 2\]"):
        emb(torch.tensor([3]))
    vec = VectorEmbedding(2, 4)
    with torch.no_grad():
        vec.null.fill_(7.0)
    out = vec(torch.randn(3, 2), null_mask=torch.tensor([True, False, False]))
    assert torch.all(out[0] == 7.0) and not torch.all(out[1] == 7.0)
    with pytest.raises(ValueError, match="2 features"):
        vec(torch.randn(3, 5))


class PlainNet(nn.Module):
    """A network with the bare ``net(t, x, cond)`` signature (no null_mask)."""

    def __init__(self):
        super().__init__()
        self.inner = MLPVelocityNet(dim=2, num_classes=3, width=32, depth=2)
        self.calls = []

    def forward(self, t, x, cond):
        self.calls.append(None if cond is None else cond.shape[0])
        return self.inner(t, x, cond)


def test_plain_net_without_null_mask_is_supported():
    torch.manual_seed(0)
    net = PlainNet()
    x, t, y = torch.randn(6, 2), torch.rand(6), torch.randint(0, 3, (6,))
    out = guided_velocity(net, t, x, y, 2.5)
    assert torch.allclose(out, -1.5 * net.inner(t, x, None) + 2.5 * net.inner(t, x, y), atol=1e-6)
    m = GuidedFlowModule(net, p_uncond=0.5)
    net.calls.clear()
    torch.manual_seed(1)
    loss = m.loss(torch.randn(64, 2), torch.randint(0, 3, (64,)))
    assert torch.isfinite(loss) and net.calls[1] is None and 0 < net.calls[0] < 64  # split: cond part + null part
    # the split forward gives what the masked forward gives
    from gf.guidance import call_net

    mask = torch.tensor([True, False, True, False, False, True])
    assert torch.allclose(call_net(net, t, x, y, mask), net.inner(t, x, y, null_mask=mask), atol=1e-6)


def test_time_of_shape_one_broadcasts(setup):
    net, x, _, y = setup
    out = guided_velocity(net, torch.tensor([0.4]), x, y, 2.0)
    assert torch.allclose(out, guided_velocity(net, torch.tensor(0.4), x, y, 2.0))
