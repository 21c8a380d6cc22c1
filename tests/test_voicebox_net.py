"""Voicebox's audio model and its duration predictor: shapes, padding, the null condition, guidance, size, training."""

from __future__ import annotations

import copy

import pytest
import torch

from gf.guidance import guided_velocity
from gf.nets import VelocityNet, VoiceboxNet
from gf.nets.voicebox import VOICEBOX_FULL_SIZE
from tasks.tts.duration import DurationPredictor


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors: one intra-op thread is faster, and much faster on a shared machine; restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


M, PHONES = 6, 10
TINY = dict(n_mels=M, num_phones=PHONES, d_model=32, num_layers=3, num_heads=2, conv_pos_kernel=5, conv_pos_groups=4)
CONFIGS = [
    TINY,
    {**TINY, "num_layers": 4, "conv_pos_kernel": 4, "phone_dim": 8},  # even depth (every layer paired), even kernel
    {**TINY, "num_layers": 1, "ff_mult": 2},  # a single middle layer, no skips
]


def _net(cfg: dict, seed: int = 0) -> VoiceboxNet:
    torch.manual_seed(seed)
    net = VoiceboxNet(**cfg).eval()
    with torch.no_grad():  # a non-trivial output layer (default init is fine; make sure outputs are not tiny)
        net.out.weight.mul_(3.0)
    return net


def _batch(lengths: list[int], total: int | None = None, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, dict]:
    g = torch.Generator().manual_seed(seed)
    b, total = len(lengths), total or max(lengths)
    frame_mask = torch.arange(total)[None, :] < torch.tensor(lengths)[:, None]
    x = torch.randn(b, total, M, generator=g)
    context = torch.randn(b, total, M, generator=g) * (torch.rand(b, total, 1, generator=g) < 0.5)
    phones = torch.randint(0, PHONES, (b, total), generator=g)
    # garbage at padding: the net must not look at it
    x = torch.where(frame_mask[..., None], x, 100.0)
    context = torch.where(frame_mask[..., None], context, -50.0)
    t = torch.rand(b, generator=g)
    return t, x, {"phones": phones, "context": context, "frame_mask": frame_mask}


@pytest.mark.parametrize("cfg", CONFIGS)
def test_shape_and_zero_at_padding(cfg):
    net = _net(cfg)
    t, x, cond = _batch([9, 5, 1])
    out = net(t, x, cond)
    assert out.shape == x.shape and torch.isfinite(out).all()
    assert (out[~cond["frame_mask"]] == 0).all()
    assert out[cond["frame_mask"]].abs().min() > 0
    assert net(0.5, x, None).shape == x.shape  # scalar time, null condition
    assert net(torch.tensor([0.5]), x, None).shape == x.shape


@pytest.mark.parametrize("cfg", CONFIGS)
def test_padding_invariance(cfg):
    net = _net(cfg)
    t, x, cond = _batch([7, 12, 3], total=12)
    out = net(t, x, cond)
    for i, n in enumerate([7, 12, 3]):
        # alone, unpadded
        alone = net(t[i : i + 1], x[i : i + 1, :n], {k: v[i : i + 1, :n] for k, v in cond.items()})
        torch.testing.assert_close(out[i : i + 1, :n], alone, atol=1e-5, rtol=0)
        # with extra padding appended (and NaN in it)
        pad = 5
        xp = torch.cat([x[i : i + 1], torch.full((1, pad, M), float("nan"))], dim=1)
        cp = {"phones": torch.cat([cond["phones"][i : i + 1], torch.zeros(1, pad, dtype=torch.long)], dim=1),
              "context": torch.cat([cond["context"][i : i + 1], torch.full((1, pad, M), float("nan"))], dim=1),
              "frame_mask": torch.cat([cond["frame_mask"][i : i + 1], torch.zeros(1, pad, dtype=torch.bool)], dim=1)}
        padded = net(t[i : i + 1], xp, cp)
        torch.testing.assert_close(padded[:, :n], alone, atol=1e-5, rtol=0)
        assert (padded[:, n:] == 0).all()


@pytest.mark.parametrize("cfg", CONFIGS[:2])
def test_null_mask_equals_null_condition(cfg):
    net = _net(cfg)
    t, x, cond = _batch([8, 8, 8])
    mixed = net(t, x, cond, null_mask=torch.tensor([True, False, True]))
    null = net(t, x, None)
    full = net(t, x, cond)
    torch.testing.assert_close(mixed[[0, 2]], null[[0, 2]], atol=1e-6, rtol=0)
    torch.testing.assert_close(mixed[1], full[1], atol=1e-6, rtol=0)
    assert not torch.allclose(mixed[1], null[1], atol=1e-3)
    # the null phone is learned, not phone 0 / zeros: a zero context with phone 0 differs from the null
    zero = net(t, x, {"phones": torch.zeros_like(cond["phones"]), "context": torch.zeros_like(x)})
    assert not torch.allclose(zero, null, atol=1e-3)


@pytest.mark.parametrize("cfg", CONFIGS[:2])
def test_null_path_ignores_phones_and_context_not_frame_mask(cfg):
    net = _net(cfg)
    t, x, cond = _batch([10, 6])
    null_mask = torch.tensor([True, True])
    a = net(t, x, cond, null_mask=null_mask)
    other = {**cond, "phones": torch.randint(0, PHONES, cond["phones"].shape), "context": torch.randn_like(x)}
    torch.testing.assert_close(net(t, x, other, null_mask=null_mask), a, atol=0, rtol=0)
    # frame_mask is kept under the null condition: padding stays zero and is ignored
    assert (a[1, 6:] == 0).all()
    alone = net(t[1:], x[1:, :6], {k: v[1:, :6] for k, v in cond.items()}, null_mask=null_mask[1:])
    torch.testing.assert_close(a[1:, :6], alone, atol=1e-5, rtol=0)
    # and the conditional path does use them
    assert not torch.allclose(net(t, x, other), net(t, x, cond), atol=1e-3)


@pytest.mark.parametrize("w", [2.5, -0.5, "per-sample"])
def test_guided_one_batch_forward_matches_two_forwards(w):
    net = _net(TINY)
    t, x, cond = _batch([9, 4, 7])
    if w == "per-sample":
        w = torch.tensor([0.0, 1.0, 3.0])
    guided = guided_velocity(net, t, x, cond, w)
    u_cond = net(t, x, cond)
    u_null = net(t, x, cond, null_mask=torch.ones(3, dtype=torch.bool))
    wt = w.reshape(-1, 1, 1) if isinstance(w, torch.Tensor) else w
    torch.testing.assert_close(guided, u_null + wt * (u_cond - u_null), atol=1e-5, rtol=0)
    assert (guided[~cond["frame_mask"]] == 0).all()


def test_overfits_a_tiny_batch_and_trains_the_null_phone():
    torch.manual_seed(0)
    net = VoiceboxNet(**{**TINY, "num_layers": 2})
    t, x1, cond = _batch([16, 12, 9, 16], seed=3)
    x1 = torch.where(cond["frame_mask"][..., None], x1, 0.0)
    g = torch.Generator().manual_seed(4)
    x0 = torch.randn(x1.shape, generator=g)
    tt = t[:, None, None]
    xt, target = (1 - tt) * x0 + tt * x1, x1 - x0
    null_mask = torch.tensor([False, True, False, False])
    fm = cond["frame_mask"][..., None]
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(50):
        pred = net(t, xt, cond, null_mask=null_mask)
        loss = ((pred - target) ** 2 * fm).sum() / (fm.sum() * M)
        opt.zero_grad()
        loss.backward()
        if not losses:
            grad = net.phone_emb.weight.grad
            assert grad[PHONES].abs().sum() > 0  # the null row gets gradients from the null sample
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses[::10]


def test_init_args_and_deepcopy():
    net = VoiceboxNet(**CONFIGS[1])
    assert isinstance(net, VelocityNet)
    assert net.init_args == {**dict(ff_mult=4, dropout=0.0, two_time=False), **CONFIGS[1]}
    assert net.class_path == "gf.nets.voicebox.VoiceboxNet"
    rebuilt = VoiceboxNet(**net.init_args)
    assert sum(p.numel() for p in rebuilt.parameters()) == sum(p.numel() for p in net.parameters())
    assert copy.deepcopy(net).init_args == net.init_args


def test_voicebox_full_size_parameter_count():
    """Voicebox (24 layers, 16 heads, d_model 1024, FFN 4096) has ~330M parameters; built on the meta device."""
    assert VOICEBOX_FULL_SIZE == {"d_model": 1024, "num_layers": 24, "num_heads": 16, "ff_mult": 4}
    with torch.device("meta"):
        net = VoiceboxNet.voicebox_full()
        default = VoiceboxNet()
    n = sum(p.numel() for p in net.parameters())
    assert n == 332_520_036
    assert n == pytest.approx(330e6, rel=0.01)
    assert net.init_args["d_model"] == 1024 and net.init_args["num_layers"] == 24
    assert sum(p.numel() for p in default.parameters()) == 7_229_156


def test_errors():
    net = VoiceboxNet(**TINY)
    t, x, cond = _batch([5, 3])
    with pytest.raises(ValueError, match=r"\(B, T, 6\)"):
        net(t, x[..., :4], cond)
    with pytest.raises(ValueError, match="unknown cond key"):
        net(t, x, {**cond, "text": cond["phones"]})
    with pytest.raises(ValueError, match="needs 'phones'"):
        net(t, x, {"context": cond["context"]})
    with pytest.raises(ValueError, match=r"cond\['frame_mask'\] must have shape"):
        net(t, x, {**cond, "frame_mask": cond["frame_mask"][:, :2]})
    with pytest.raises(ValueError, match=r"ids must be in \[0, 9\]"):
        net(t, x, {**cond, "phones": torch.full_like(cond["phones"], PHONES)})
    with pytest.raises(ValueError, match="null_mask must have shape"):
        net(t, x, cond, null_mask=torch.ones(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="conv_pos_groups"):
        VoiceboxNet(**{**TINY, "conv_pos_groups": 5})
    with pytest.raises(ValueError, match="num_heads"):
        VoiceboxNet(**{**TINY, "num_heads": 5})


# ---------------------------------------------------------------------------------------------- duration model

def _phones(lengths: list[int], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    p = max(lengths)
    mask = torch.arange(p)[None, :] < torch.tensor(lengths)[:, None]
    ids = torch.randint(2, PHONES, (len(lengths), p), generator=g) * mask
    durations = (ids + 1) * mask  # a deterministic function of the phone, learnable
    return ids, durations, mask


def test_duration_loss_is_finite_and_differentiable():
    torch.manual_seed(0)
    model = DurationPredictor(PHONES, d_model=32, num_layers=2, num_heads=2)
    ids, dur, mask = _phones([6, 1, 9, 0, 4])  # an empty sample too
    loss = model.loss(ids, dur, mask, generator=torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_span_mask_statistics():
    lengths = torch.randint(0, 40, (2000,), generator=torch.Generator().manual_seed(0))
    mask = torch.arange(40)[None, :] < lengths[:, None]
    masked = DurationPredictor.span_mask(mask, torch.Generator().manual_seed(1))
    assert not (masked & ~mask).any()
    n, k = mask.sum(1), masked.sum(1)
    frac = k[n > 0].float() / n[n > 0]
    assert ((frac >= 0.7) & (frac <= 1.0)).all()
    assert (k[n == 0] == 0).all()
    # contiguous: exactly one 0->1 transition per non-empty sample
    starts = (masked[:, 1:] & ~masked[:, :-1]).sum(1) + masked[:, 0]
    assert (starts[n > 0] == 1).all()
    # 20% fully masked, plus the partial spans that round up to everything: P(ceil(f n) = n) = min(1, 1 / (0.3 n))
    long = n >= 20
    full = (k == n)[long].float().mean()
    expected = 0.2 + 0.8 * (1.0 / (0.3 * n[long].float())).clamp(max=1.0).mean()
    assert abs(float(full) - float(expected)) < 0.04
    # spans start at varied positions
    first = masked.float().argmax(1)[long & (k < n)]
    assert first.unique().numel() > 3


def test_duration_predict_copies_known_and_is_at_least_one():
    torch.manual_seed(0)
    model = DurationPredictor(PHONES, d_model=32, num_layers=2, num_heads=2).train()
    ids, dur, mask = _phones([7, 3, 5])
    with torch.no_grad():  # push predictions towards 0 frames to exercise the clamp
        model.out.bias.fill_(-5.0)
    known = torch.zeros_like(mask)
    known[:, :2] = True
    known &= mask
    frames = model.predict(ids, mask, known_durations=dur * 3, known=known)
    assert frames.dtype == torch.long and model.training  # mode restored
    assert (frames[known] == (dur * 3)[known]).all()
    assert (frames[mask & ~known] >= 1).all() and (frames[~mask] == 0).all()
    plain = model.predict(ids, mask)
    assert (plain[mask] >= 1).all() and (plain[~mask] == 0).all()
    # deterministic (no dropout in predict)
    assert torch.equal(plain, model.predict(ids, mask))
    with pytest.raises(ValueError, match="together"):
        model.predict(ids, mask, known_durations=dur)


def test_duration_overfits_a_tiny_set():
    torch.manual_seed(0)
    model = DurationPredictor(PHONES, d_model=32, num_layers=2, num_heads=2, dropout=0.0)
    ids, dur, mask = _phones([8, 6, 8, 5], seed=2)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(80):
        loss = model.loss(ids, dur, mask, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-10:]) / 10 < 0.3 * sum(losses[:5]) / 5, losses[::10]
    pred = model.predict(ids, mask)
    assert ((pred - dur).abs()[mask].float().mean()) < 1.5
