"""The batched / two-pass choice of the guided field (gf.guidance ``batched=``): the rule and that both paths agree."""

import pytest
import torch
from torch import nn

import gf.guidance.field as G
from gf.guidance import GuidedField, choose_batched, guidance_batching, guided_velocity
from gf.module import GuidedFlowModule
from gf.nets import ADMUNet, MLPVelocityNet, TemporalUNet, VoiceboxNet
from gf.guidance.schedules import parse_guidance


class Recorder(nn.Module):
    """Records the batch size of every forward of the wrapped net."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.batches = inner, []

    def forward(self, t, x, cond=None, null_mask=None):
        self.batches.append(x.shape[0])
        return self.inner(t, x, cond, null_mask)


# --- the rule -------------------------------------------------------------------------------------------------

def test_rule_batched_on_accelerators_whatever_the_size():
    assert choose_batched("cuda", 4096, 1e12)
    assert choose_batched("mps", 1, None)


def test_rule_on_cpu_is_a_work_threshold():
    assert choose_batched("cpu", 1, 1e6)
    assert choose_batched("cpu", 8, 1e9, max_flops=8e9)  # exactly at the threshold: batched
    assert not choose_batched("cpu", 9, 1e9, max_flops=8e9)
    assert choose_batched("cpu", 10**6, None)  # unknown cost: batched
    assert choose_batched("cpu", 64, G.CPU_BATCHED_MAX_FLOPS / 64)
    assert not choose_batched("cpu", 64, 2 * G.CPU_BATCHED_MAX_FLOPS / 64)


@pytest.mark.parametrize("text,value", [("auto", "auto"), ("1", True), ("true", True), ("0", False), ("off", False),
                                        (True, True), (False, False)])
def test_parse_batched(text, value):
    assert G._parse_batched(text) == value


def test_parse_batched_rejects_other_values():
    with pytest.raises(ValueError, match="GF_CFG_BATCHED"):
        G._parse_batched("sometimes")


def test_guidance_batching_sets_and_restores_the_default():
    before = G._BATCHED_DEFAULT
    with guidance_batching(False):
        assert G._BATCHED_DEFAULT is False
        with guidance_batching("auto"):
            assert G._BATCHED_DEFAULT == "auto"
        assert G._BATCHED_DEFAULT is False
    assert G._BATCHED_DEFAULT == before


def test_linear_flops_are_counted_and_hooks_removed():
    net = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))
    hooks_before = len(nn.modules.module._global_forward_hooks)
    out, flops = G._counted_call(lambda: net(torch.randn(3, 4)))
    assert out.shape == (3, 2)
    assert flops == 2 * 3 * (4 * 8 + 8 * 2)
    assert len(nn.modules.module._global_forward_hooks) == hooks_before


def test_conv_flops_are_counted():
    conv = nn.Conv1d(4, 6, 5, padding=2, groups=2)
    _, flops = G._counted_call(lambda: conv(torch.randn(2, 4, 10)))
    assert flops == 2 * (4 // 2 * 5) * (2 * 6 * 10)


def test_auto_counts_on_the_first_batched_forward_then_follows_the_rule(monkeypatch):
    torch.manual_seed(0)
    net = Recorder(MLPVelocityNet(dim=2, num_classes=3, width=16, depth=2))
    x, t, y = torch.randn(5, 2), torch.rand(5), torch.randint(0, 3, (5,))
    monkeypatch.setattr(G, "CPU_BATCHED_MAX_FLOPS", 0.0)  # any work is "too much": two passes once counted
    first = guided_velocity(net, t, x, y, 2.0, batched="auto")
    assert net.batches == [10]  # the first call is batched (and counted), no extra forward
    second = guided_velocity(net, t, x, y, 2.0, batched="auto")
    assert net.batches == [10, 5, 5]
    assert torch.allclose(first, second, atol=1e-5)
    monkeypatch.setattr(G, "CPU_BATCHED_MAX_FLOPS", 1e18)
    guided_velocity(net, t, x, y, 2.0, batched="auto")
    assert net.batches[-1] == 10


def test_forced_modes_do_what_they_say():
    net = Recorder(MLPVelocityNet(dim=2, num_classes=3, width=16, depth=2))
    x, t, y = torch.randn(4, 2), torch.rand(4), torch.randint(0, 3, (4,))
    guided_velocity(net, t, x, y, 2.0, batched=True)
    guided_velocity(net, t, x, y, 2.0, batched=False)
    with guidance_batching(False):
        guided_velocity(net, t, x, y, 2.0)
    assert net.batches == [8, 4, 4, 4, 4]


# --- both paths compute the same field ------------------------------------------------------------------------

def _nets():
    torch.manual_seed(0)
    mlp = MLPVelocityNet(dim=2, num_classes=4, width=32, depth=2)
    unet = ADMUNet(image_size=8, in_channels=1, model_channels=8, num_res_blocks=1, channel_mult=(1, 2),
                   attention_resolutions=(4,), num_head_channels=8, dropout=0.0, num_classes=4)
    temporal = TemporalUNet(transition_dim=3, horizon=8, dim=8, dim_mults=(1, 2), cond_dim=1)
    voice = VoiceboxNet(n_mels=6, num_phones=10, d_model=16, num_layers=2, num_heads=2, conv_pos_groups=4)
    b = 3
    mask = torch.ones(b, 7, dtype=torch.bool)
    mask[-1, 4:] = False  # a padded batch: the null pass must keep the padding mask
    return [
        ("mlp", mlp, torch.randn(b, 2), torch.randint(0, 4, (b,))),
        ("unet", unet, torch.randn(b, 1, 8, 8), torch.randint(0, 4, (b,))),
        ("temporal", temporal, torch.randn(b, 8, 3), torch.rand(b, 1)),
        ("voicebox", voice, torch.randn(b, 7, 6),
         {"phones": torch.randint(0, 10, (b, 7)), "context": torch.randn(b, 7, 6), "frame_mask": mask}),
    ]


@pytest.mark.parametrize("case", _nets(), ids=lambda c: c[0])
@pytest.mark.parametrize("guidance", [2.0, -0.5, "per_sample", "interval:2.5:0.2:0.8"])
def test_batched_and_two_pass_agree(case, guidance):
    _, net, x, cond = case
    net.eval()
    b = x.shape[0]
    w = torch.linspace(0.0, 3.0, b) if guidance == "per_sample" else parse_guidance(guidance)
    t = torch.tensor(0.4)
    with torch.no_grad():
        yb = guided_velocity(net, t, x, cond, w, batched=True)
        yt = guided_velocity(net, t, x, cond, w, batched=False)
        ya = guided_velocity(net, t, x, cond, w, batched="auto")
        yf = GuidedField(net, cond, w, batched=False)(t, x)
        yg = GuidedField(net, cond, w, batched=True)(t, x)
    for y in (yt, ya, yf, yg):
        assert torch.allclose(yb, y, atol=5e-5, rtol=1e-5), (yb - y).abs().max()  # float32 batch-composition noise


def test_guided_field_builds_the_condition_stack_once(monkeypatch):
    calls = []
    real = G.stack_conditions
    monkeypatch.setattr(G, "stack_conditions", lambda c: calls.append(1) or real(c))
    net = MLPVelocityNet(dim=2, num_classes=3, width=16, depth=2).eval()
    y = torch.randint(0, 3, (4,))
    field = GuidedField(net, y, 2.0, batched=True)
    for s in range(5):
        field(torch.tensor(s / 5), torch.randn(4, 2))
    assert len(calls) == 1


def test_module_sample_is_the_same_either_way():
    torch.manual_seed(0)
    module = GuidedFlowModule(MLPVelocityNet(dim=2, num_classes=3, width=16, depth=2), data_shape=(2,)).eval()
    y = torch.arange(6) % 3
    out = {}
    for mode in (True, False, "auto"):
        with guidance_batching(mode):
            out[mode] = module.sample(cond=y, guidance=2.0, steps=8, solver="midpoint",
                                      generator=torch.Generator().manual_seed(1))
    assert torch.allclose(out[True], out[False], atol=1e-5)
    assert torch.allclose(out[True], out["auto"], atol=1e-5)
