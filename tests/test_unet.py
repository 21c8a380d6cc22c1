import pytest
import torch

from gf.nets import ADMUNet
from gf.nets.unet import AttentionBlock, norm_groups


def tiny(**kw):
    args = dict(image_size=16, in_channels=1, model_channels=16, num_res_blocks=1, channel_mult=(1, 2),
                attention_resolutions=(8,), num_head_channels=8, dropout=0.0, num_classes=10)
    args.update(kw)
    return ADMUNet(**args)


@pytest.mark.parametrize("kw", [{}, {"in_channels": 3, "channel_mult": (1, 2, 2), "image_size": 32},
                                {"num_classes": None}])
def test_shapes(kw):
    net = tiny(**kw)
    c, s = net.in_channels, net.image_size
    x = torch.randn(3, c, s, s)
    y = None if kw.get("num_classes", 10) is None else torch.tensor([0, 4, 9])
    assert net(torch.rand(3), x, y).shape == x.shape
    assert net(torch.tensor(0.5), x, y).shape == x.shape  # scalar time


def test_null_class_path():
    torch.manual_seed(0)
    net = tiny().eval()
    for p in net.parameters():  # zero-initialised output layers would hide the condition; randomise
        torch.nn.init.normal_(p, std=0.05)
    x, t, y = torch.randn(4, 1, 16, 16), torch.rand(4), torch.tensor([1, 2, 3, 4])
    mask = torch.tensor([True, False, True, False])
    out = net(t, x, y, null_mask=mask)
    uncond, cond = net(t, x, None), net(t, x, y)
    assert torch.allclose(out[mask], uncond[mask], atol=1e-5) and torch.allclose(out[~mask], cond[~mask], atol=1e-5)
    assert not torch.allclose(uncond, cond, atol=1e-4)


def test_paper_width_196_is_supported():
    assert norm_groups(196) == 28 and norm_groups(192) == 32 and norm_groups(392) == 28
    attn = AttentionBlock(196, 64)
    assert attn.heads == 3 and attn.qkv.out_channels == 3 * 192
    net = tiny(model_channels=196, num_head_channels=64, image_size=8, channel_mult=(1,), attention_resolutions=(8,))
    x = torch.randn(2, 1, 8, 8)
    assert net(torch.rand(2), x, torch.tensor([0, 1])).shape == x.shape


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="divisible"):
        tiny(image_size=18, channel_mult=(1, 2, 2))
    with pytest.raises(ValueError, match=r"\(B, 1, 16, 16\)"):
        tiny()(torch.rand(2), torch.randn(2, 3, 16, 16), torch.tensor([0, 1]))


@pytest.mark.parametrize("channels,groups", [(16, 4), (32, 8), (48, 12), (64, 16), (128, 32), (3, 1), (196, 28)])
def test_norm_groups_keep_several_channels_per_group(channels, groups):
    assert norm_groups(channels) == groups


def test_per_image_offset_survives_the_normalisation():
    """The DDPM defect of the first MNIST baseline: with one channel per group (16 groups for 16 channels)
    GroupNorm is InstanceNorm, and a per-image, per-channel constant (the input's DC carried by the skip
    path) vanishes; with >= 4 channels per group it survives as a difference between the group's channels."""
    torch.manual_seed(0)
    h, direction = torch.randn(2, 16, 8, 8), torch.randn(16)[None, :, None, None]
    for groups, survives in [(16, False), (norm_groups(16), True)]:
        norm = torch.nn.GroupNorm(groups, 16)
        change = (norm(h + 0.5 * direction) - norm(h)).abs().max()
        assert (change > 0.05) == survives, (groups, float(change))
    net = tiny(model_channels=16)
    assert all(m.num_channels // m.num_groups >= 4 for m in net.modules() if isinstance(m, torch.nn.GroupNorm))
