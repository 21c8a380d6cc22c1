"""The TTS conditioning levers of VoiceboxNet and TTSFlowModule: a ConvNeXt text encoder over the phone sequence,
the frame's position in its phone, a text prior (and the flow from it), and text / prompt dropped apart.

Each option alone and all together: shapes, padding independence, off == the net before the options (the code of
commit 7da0c49 and a forward written out here), the drop keys against the input projection's input built by
hand, errors, the prior's loss, the prior source's round trip with an exact velocity, and training steps."""

from __future__ import annotations

import math
import subprocess
import types
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from datamodules.audio import MelFrontend
from gf.nets.voicebox import ConvNeXtBlock, VoiceboxNet, frame_phone_index, phone_position_features
from gf.training.meanflow import MeanFlowObjective
from tasks.tts.module import Prompt, TTSFlowModule

ROOT = Path(__file__).resolve().parents[1]
OLD_COMMIT = "7da0c497ecac3b3b1b8830a13b85a85e96030f44"  # VoiceboxNet before the conditioning options

M, PHONES = 6, 10
TINY = dict(n_mels=M, num_phones=PHONES, d_model=32, num_layers=2, num_heads=2, conv_pos_kernel=5, conv_pos_groups=4)
OPTIONS = {
    "encoder": dict(text_encoder_layers=2, text_encoder_kernel=3),
    "position": dict(phone_position=True),
    "prior": dict(prior=True),
    "all": dict(text_encoder_layers=2, text_encoder_kernel=3, phone_position=True, prior=True),
}
OPTION_IDS = list(OPTIONS)
DURS = [[2, 3, 0, 4, 1], [3, 1, 2], [1, 1, 1, 1, 2, 1]]  # 10, 6 and 7 frames; a zero-length phone inside the first


pytestmark = pytest.mark.usefixtures("one_thread")


def _net(opts: dict | None = None, seed: int = 0, **extra) -> VoiceboxNet:
    torch.manual_seed(seed)
    net = VoiceboxNet(**TINY, **(opts or {}), **extra).eval()
    with torch.no_grad():  # non-trivial outputs and a null phone unlike any other
        net.out.weight.mul_(3.0)
    return net


def _cond(durs: list[list[int]], T: int | None = None, P: int | None = None, seed: int = 1, phone_mask: bool = True):
    """``(t, x, cond)`` for the given per-phone durations, with garbage at every padded frame and phone."""
    g = torch.Generator().manual_seed(seed)
    b = len(durs)
    lengths = [sum(d) for d in durs]
    T, P = T or max(lengths), P or max(len(d) for d in durs)
    ids = torch.randint(0, PHONES, (b, P), generator=g)  # the padded phones' ids are garbage too
    dur = torch.zeros(b, P, dtype=torch.long)
    pm = torch.zeros(b, P, dtype=torch.bool)
    phones = torch.zeros(b, T, dtype=torch.long)
    for i, d in enumerate(durs):
        dur[i, :len(d)], pm[i, :len(d)] = torch.tensor(d), True
        phones[i, :lengths[i]] = torch.repeat_interleave(ids[i, :len(d)], torch.tensor(d))
    fm = torch.arange(T)[None, :] < torch.tensor(lengths)[:, None]
    x = torch.where(fm[..., None], torch.randn(b, T, M, generator=g), 100.0)
    context = torch.randn(b, T, M, generator=g) * (torch.rand(b, T, 1, generator=g) < 0.5)
    context = torch.where(fm[..., None], context, -50.0)
    cond = {"phones": phones, "context": context, "frame_mask": fm, "phone_ids": ids, "durations": dur}
    if phone_mask:
        cond["phone_mask"] = pm
    return torch.rand(b, generator=g), x, cond


def _one(t, x, cond, i: int, n: int, p: int):
    """Sample ``i`` alone, cut to its ``n`` frames and ``p`` phones."""
    sub = {k: (v[i:i + 1, :p] if k in ("phone_ids", "durations", "phone_mask") else
               v[i:i + 1] if k.startswith("drop_") else v[i:i + 1, :n]) for k, v in cond.items()}
    return t[i:i + 1], x[i:i + 1, :n], sub


def _inp_input(net: VoiceboxNet, *args, **kw) -> torch.Tensor:
    """What the input projection ``net.inp`` was given in ``net(*args, **kw)``."""
    seen = []
    handle = net.inp.register_forward_pre_hook(lambda mod, a: seen.append(a[0].detach().clone()))
    try:
        net(*args, **kw)
    finally:
        handle.remove()
    return seen[0]


def _spread(rows: torch.Tensor, durs: list[int]) -> torch.Tensor:
    """Per-phone rows ``(P, C)`` repeated over their frames, the independent way (``repeat_interleave``)."""
    return torch.repeat_interleave(rows[:len(durs)], torch.tensor(durs), dim=0)


def _hand_position(durs: list[int]) -> torch.Tensor:
    """``[(k + 0.5) / d, log(1 + d)]`` of every frame, by loops."""
    return torch.tensor([[(k + 0.5) / d, math.log(1 + d)] for d in durs for k in range(d)])


# ----------------------------------------------------------------------------------------------- hand-checked parts

def test_frame_phone_index_and_position_features_by_hand():
    dur = torch.tensor([[2, 0, 3, 0], [1, 4, 0, 0]])
    phone, offset = frame_phone_index(dur, 6)
    assert phone[0, :5].tolist() == [0, 0, 2, 2, 2] and offset[0, :5].tolist() == [0, 1, 0, 1, 2]
    assert phone[1, :5].tolist() == [0, 1, 1, 1, 1] and offset[1, :5].tolist() == [0, 0, 1, 2, 3]
    pos = phone_position_features(dur, phone, offset, torch.float64)
    torch.testing.assert_close(pos[0, :5], _hand_position([2, 3]).double())
    torch.testing.assert_close(pos[1, :5], _hand_position([1, 4]).double())
    torch.testing.assert_close(pos[0, 2], torch.tensor([0.5 / 3, math.log(4)], dtype=torch.float64))
    assert torch.isfinite(pos).all()  # the padded frame (clamped phone, d floored at 1) is finite, masked later


def test_convnext_block_by_hand_and_its_receptive_field():
    torch.manual_seed(0)
    block = ConvNeXtBlock(4, kernel_size=3, ff_mult=2)
    s = torch.randn(1, 7, 4)
    w, bias = block.dwconv.weight[:, 0], block.dwconv.bias  # (C, 3), (C,)
    sp = F.pad(s[0], (0, 0, 1, 1))
    conv = torch.stack([(sp[p:p + 3].T * w).sum(1) + bias for p in range(7)])  # depthwise, zero padded, by hand
    y = F.layer_norm(conv, (4,), block.norm.weight, block.norm.bias)
    hand = s[0] + F.linear(F.gelu(F.linear(y, block.pw1.weight, block.pw1.bias)), block.pw2.weight, block.pw2.bias)
    torch.testing.assert_close(block(s)[0], hand, atol=1e-5, rtol=0)
    s2 = s.clone()
    s2[0, 4] += 1.0
    changed = (block(s2) - block(s)).abs().sum(-1)[0] > 0
    assert changed.tolist() == [False, False, False, True, True, True, False]  # kernel 3: positions 3..5 only


# ----------------------------------------------------------------------------------------------- the net, per option

@pytest.mark.parametrize("name", OPTION_IDS)
def test_shape_zero_at_padding_and_null_condition(name):
    net = _net(OPTIONS[name])
    t, x, cond = _cond(DURS)
    assert net.needs_phone_sequence
    out = net(t, x, cond)
    assert out.shape == x.shape and torch.isfinite(out).all()
    assert (out[~cond["frame_mask"]] == 0).all() and out[cond["frame_mask"]].abs().min() > 0
    assert net(0.5, x.clamp(max=5), None).shape == x.shape  # the null condition needs no phone sequence
    if net.prior:
        mu = net.prior_mel(cond)
        assert mu.shape == x.shape and (mu[~cond["frame_mask"]] == 0).all()


@pytest.mark.parametrize("name", OPTION_IDS)
def test_padding_independence(name):
    net = _net(OPTIONS[name])
    t, x, cond = _cond(DURS)
    cond["drop_text"] = torch.tensor([False, True, False])
    out = net(t, x, cond)
    for i, d in enumerate(DURS):
        n, p = sum(d), len(d)
        alone = net(*_one(t, x, cond, i, n, p))
        torch.testing.assert_close(out[i:i + 1, :n], alone, atol=1e-5, rtol=0)
        # more padding, of frames (NaN) and of phones (garbage ids, zero durations)
        _, xp, cp = _cond([d], T=n + 5, P=p + 3, seed=7)
        xp = torch.cat([x[i:i + 1, :n], torch.full((1, 5, M), float("nan"))], dim=1)
        cp.update(phones=torch.cat([cond["phones"][i:i + 1, :n], torch.zeros(1, 5, dtype=torch.long)], dim=1),
                  context=torch.cat([cond["context"][i:i + 1, :n], torch.full((1, 5, M), float("nan"))], dim=1),
                  drop_text=cond["drop_text"][i:i + 1])
        cp["phone_ids"][:, :p] = cond["phone_ids"][i, :p]
        padded = net(t[i:i + 1], xp, cp)
        torch.testing.assert_close(padded[:, :n], alone, atol=1e-5, rtol=0)
        assert (padded[:, n:] == 0).all()


@pytest.mark.parametrize("name", ["encoder", "all"])
def test_phone_mask_defaults_to_the_phones_up_to_the_last_with_a_frame(name):
    net = _net(OPTIONS[name])
    durs = [[2, 0, 3], [1, 2]]  # no trailing zero-length phone: the default mask is the sequence
    t, x, cond = _cond(durs)
    without = {k: v for k, v in cond.items() if k != "phone_mask"}
    torch.testing.assert_close(net(t, x, without), net(t, x, cond), atol=0, rtol=0)
    other = {**cond, "phone_ids": cond["phone_ids"].clone()}  # the padded phone of sample 1 changes
    other["phone_ids"][1, 2] = (cond["phone_ids"][1, 2] + 1) % PHONES
    torch.testing.assert_close(net(t, x, other), net(t, x, cond), atol=0, rtol=0)


@pytest.mark.parametrize("name", OPTION_IDS)
def test_text_features_by_hand(name):
    """The input projection's text block: the spread encoder output (or the frame's phone embedding), the position
    features and mu, built here from the parts with repeat_interleave and loops."""
    net = _net(OPTIONS[name])
    t, x, cond = _cond(DURS)
    got = _inp_input(net, t, x, cond)
    emb = net.phone_emb.weight
    for i, d in enumerate(DURS):
        n, p = sum(d), len(d)
        if net.text_encoder_layers:
            s = emb[cond["phone_ids"][i, :p]][None]
            for block in net.text_encoder.blocks:
                s = block(s)  # alone and unpadded: no mask needed
            text = _spread(s[0], d)
        else:
            text = emb[cond["phones"][i, :n]]
        if net.phone_position:
            text = torch.cat([text, _hand_position(d)], dim=-1)
        parts = [x[i, :n], cond["context"][i, :n], text]
        if net.prior:
            parts.append(net.prior_head(text))
        torch.testing.assert_close(got[i, :n], torch.cat(parts, dim=-1), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------------------- off == old

def _old_voicebox_module():
    try:
        src = subprocess.run(["git", "show", f"{OLD_COMMIT}:gf/nets/voicebox.py"], cwd=ROOT, capture_output=True,
                             text=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip(f"cannot run here: needs git and commit {OLD_COMMIT[:7]} in this checkout's history (a shallow "
                    "clone lacks it); test_off_matches_the_old_forward_written_by_hand checks the same without git")
    mod = types.ModuleType("_voicebox_7da0c49")
    exec(compile(src, "voicebox@7da0c49", "exec"), mod.__dict__)
    return mod


def _hand_old_forward(net: VoiceboxNet, t, x, cond, null_mask=None):
    """VoiceboxNet's forward as it was before the options, written out: ``inp(cat[x, context, E(phones)])``."""
    fm = cond["frame_mask"]
    null = torch.zeros(x.shape[0], dtype=torch.bool) if null_mask is None else null_mask
    phones = torch.where(null[:, None] | ~fm, torch.where(null[:, None], PHONES, 0), cond["phones"])
    ctx = torch.where(null[:, None, None] | ~fm[..., None], 0.0, cond["context"])
    xx = torch.where(fm[..., None], x, 0.0)
    h = net.conv_pos(net.inp(torch.cat([xx, ctx, net.phone_emb(phones)], dim=-1)), fm)
    h = torch.cat([net.time_emb(t)[:, None], h], dim=1)
    key = torch.cat([torch.ones(x.shape[0], 1, dtype=torch.bool), fm], dim=1)
    return torch.where(fm[..., None], net.out(net.transformer(h, key)[:, 1:]), 0.0)


def test_off_matches_the_old_forward_written_by_hand():
    """Without git: the old parameters only (their names and the input width) and the old forward, by hand."""
    off = dict(text_encoder_layers=0, text_encoder_kernel=7, phone_position=False, prior=False)
    net, explicit = _net(), _net(off)
    assert not net.needs_phone_sequence
    assert set(net.init_args) == {*TINY, "ff_mult", "phone_dim", "dropout", "two_time"}  # nothing new recorded
    assert explicit.init_args == net.init_args
    old_parts = ("phone_emb.", "inp.", "conv_pos.", "time_emb.", "transformer.", "out.")
    assert all(k.startswith(old_parts) for k in net.state_dict())
    assert net.inp.in_features == 2 * net.n_mels + net.phone_emb.embedding_dim  # cat[x, context, E(phones)]
    t, x, cond = _cond(DURS)
    base = {k: cond[k] for k in ("phones", "context", "frame_mask")}
    for kw in ({}, {"null_mask": torch.tensor([False, True, False])}):
        want = _hand_old_forward(net, t, x, base, kw.get("null_mask"))
        torch.testing.assert_close(net(t, x, base, **kw), want, atol=1e-5, rtol=0)
        assert torch.equal(explicit(t, x, base, **kw), net(t, x, base, **kw))
        assert torch.equal(net(t, x, cond, **kw), net(t, x, base, **kw))  # sequence keys ignored without options


def test_off_is_the_net_before_the_options():
    off = dict(text_encoder_layers=0, text_encoder_kernel=7, phone_position=False, prior=False)
    net = _net()
    explicit = _net(off)
    assert not net.needs_phone_sequence
    assert set(net.init_args) == {*TINY, "ff_mult", "phone_dim", "dropout", "two_time"}  # nothing new recorded
    assert explicit.init_args == net.init_args
    old_mod = _old_voicebox_module()
    torch.manual_seed(0)
    old = old_mod.VoiceboxNet(**TINY).eval()
    assert [(k, v.shape) for k, v in old.state_dict().items()] == [(k, v.shape) for k, v in net.state_dict().items()]
    assert old.init_args == net.init_args
    old.load_state_dict(net.state_dict())
    t, x, cond = _cond(DURS)
    base = {k: cond[k] for k in ("phones", "context", "frame_mask")}
    null = torch.tensor([False, True, False])
    for kw in ({}, {"null_mask": null}):
        want = old(t, x, base, **kw)
        assert torch.equal(net(t, x, base, **kw), want)  # bit for bit
        assert torch.equal(explicit(t, x, base, **kw), want)
        assert torch.equal(net(t, x, cond, **kw), want)  # the sequence keys are ignored by a net without options
        torch.testing.assert_close(_hand_old_forward(net, t, x, base, kw.get("null_mask")), want, atol=1e-5, rtol=0)
    assert torch.equal(net(t, x, None), old(t, x, None))


def test_off_module_condition_and_draws_are_unchanged():
    """A module with an old net and no part dropout builds the old condition and draws what it drew."""
    m = _module()
    b = _batch()
    seen = []
    forward = m.net.forward
    m.net.forward = lambda t, x, cond=None, null_mask=None, r=None: seen.append(sorted(cond)) or forward(t, x, cond, null_mask, r)
    flow, dur = m.tts_losses(b, generator=torch.Generator().manual_seed(0))
    assert seen == [["context", "frame_mask", "phones"]]
    from tasks.tts.module import draw_frame_spans  # the old recipe, drawn by hand from the same generator
    g = torch.Generator().manual_seed(0)
    span = draw_frame_spans(b["lengths"], b["x"].shape[1], m.mask_fraction, m.p_text_only, g) & b["frame_mask"]
    cond = {"phones": b["phones"], "context": b["x"] * (~span)[..., None], "frame_mask": b["frame_mask"]}
    m.net.forward = forward
    want = m.loss(b["x"], cond, generator=g, loss_mask=span[..., None])
    assert torch.equal(flow, want)
    assert set(m.tts_loss_terms(b, torch.Generator().manual_seed(0))) == {"flow", "duration"}


# ----------------------------------------------------------------------------------------------- dropping parts

@pytest.mark.parametrize("name", [None, *OPTION_IDS])
def test_drop_text_is_the_null_phone_path_and_keeps_the_context(name):
    net = _net(OPTIONS.get(name))
    t, x, cond = _cond(DURS)
    cond = cond if net.needs_phone_sequence else {k: cond[k] for k in ("phones", "context", "frame_mask")}
    dropped = net.drop_condition(cond, "text")
    got = _inp_input(net, t, x, dropped)
    null = net.phone_emb.weight[PHONES]
    fm = cond["frame_mask"]
    for i, d in enumerate(DURS):
        n = sum(d)
        zeros = torch.zeros(n, (2 if net.phone_position else 0) + (M if net.prior else 0))
        want = torch.cat([x[i, :n], cond["context"][i, :n], null.expand(n, -1), zeros], dim=-1)
        torch.testing.assert_close(got[i, :n], want, atol=0, rtol=0)
    out = net(t, x, dropped)
    # the text does not matter any more, the context does
    other = {**dropped, "phones": torch.randint(0, PHONES, cond["phones"].shape)}
    if net.needs_phone_sequence:
        other.update(phone_ids=torch.randint(0, PHONES, cond["phone_ids"].shape),
                     durations=torch.tensor([[1, 1, 1, 1, 6, 0], [6, 0, 0, 0, 0, 0], [2, 5, 0, 0, 0, 0]]),
                     phone_mask=None)
        other = {k: v for k, v in other.items() if v is not None}
    torch.testing.assert_close(net(t, x, other), out, atol=1e-6, rtol=0)
    assert not torch.allclose(net(t, x, {**dropped, "context": torch.randn_like(x)})[fm], out[fm], atol=1e-3)
    assert not torch.allclose(net(t, x, cond)[fm], out[fm], atol=1e-3)
    if name is None:  # the old net: the null phones with the context kept, by the old forward written out
        hand = _hand_old_forward(net, t, x, {**cond, "phones": torch.full_like(cond["phones"], PHONES)})
        torch.testing.assert_close(out, hand, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", [None, *OPTION_IDS])
def test_drop_prompt_zeros_the_context_only(name):
    net = _net(OPTIONS.get(name))
    t, x, cond = _cond(DURS)
    cond = cond if net.needs_phone_sequence else {k: cond[k] for k in ("phones", "context", "frame_mask")}
    dropped = net.drop_condition(cond, ["prompt"])
    full_in, got = _inp_input(net, t, x, cond), _inp_input(net, t, x, dropped)
    want = full_in.clone()
    want[..., M:2 * M] = 0.0
    assert torch.equal(got, want)
    assert full_in[..., M:2 * M].abs().sum() > 0
    torch.testing.assert_close(net(t, x, dropped), net(t, x, {**cond, "context": torch.zeros_like(x)}), atol=0, rtol=0)
    per_sample = {**cond, "drop_prompt": torch.tensor([True, False, False])}
    out = net(t, x, per_sample)
    torch.testing.assert_close(out[:1], net(t, x, dropped)[:1], atol=1e-5, rtol=0)
    torch.testing.assert_close(out[1:], net(t, x, cond)[1:], atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", [None, *OPTION_IDS])
def test_null_mask_still_drops_both(name):
    net = _net(OPTIONS.get(name))
    t, x, cond = _cond([[2, 3, 1], [1, 5]])  # every frame valid: the null condition cond=None is comparable
    cond = cond if net.needs_phone_sequence else {k: cond[k] for k in ("phones", "context", "frame_mask")}
    ones = torch.ones(2, dtype=torch.bool)
    both = net(t, x, cond, null_mask=ones)
    torch.testing.assert_close(both, net(t, x, net.drop_condition(cond, ("text", "prompt"))), atol=0, rtol=0)
    torch.testing.assert_close(both, net(t, x, None), atol=1e-6, rtol=0)
    got = _inp_input(net, t, x, cond, null_mask=ones)
    extra = torch.zeros(2, 6, (2 if net.phone_position else 0) + (M if net.prior else 0))
    want = torch.cat([x, torch.zeros_like(x), net.phone_emb.weight[PHONES].expand(2, 6, -1), extra], dim=-1)
    torch.testing.assert_close(got, want, atol=0, rtol=0)


def test_drop_condition():
    net = _net(OPTIONS["all"])
    assert VoiceboxNet.condition_parts == ("text", "prompt")
    _, _, cond = _cond(DURS)
    out = net.drop_condition(cond, "text")
    assert out is not cond and set(out) == {*cond, "drop_text", "drop_prompt"} and "drop_text" not in cond
    assert out["drop_text"].dtype == torch.bool and out["drop_text"].tolist() == [True] * 3
    assert out["drop_prompt"].dtype == torch.bool and out["drop_prompt"].tolist() == [False] * 3  # every part's key
    kept = net.drop_condition({**cond, "drop_prompt": torch.tensor([True, False, True])}, "text")
    assert kept["drop_prompt"].tolist() == [True, False, True] and kept["drop_text"].all()  # a given drop is kept
    assert all(out[k] is cond[k] for k in cond)  # a shallow copy
    both = net.drop_condition(cond, ("text", "prompt"))
    assert both["drop_text"].all() and both["drop_prompt"].all()
    assert net.drop_condition(None, "text") is None
    with pytest.raises(ValueError, match="'speaker'"):
        net.drop_condition(cond, ["text", "speaker"])


# ----------------------------------------------------------------------------------------------- errors

def test_errors_name_the_key_and_the_option():
    net = _net(OPTIONS["encoder"])
    t, x, cond = _cond(DURS)
    for key in ("phone_ids", "durations"):
        with pytest.raises(ValueError, match=rf"needs '{key}'.*text_encoder_layers=2"):
            net(t, x, {k: v for k, v in cond.items() if k != key})
    with pytest.raises(ValueError, match=r"needs 'durations'.*phone_position=True"):
        _net(OPTIONS["position"])(t, x, {k: v for k, v in cond.items() if k != "durations"})
    short, long = cond["durations"].clone(), cond["durations"].clone()
    short[1, 0] -= 1
    long[2, 0] += 1
    with pytest.raises(ValueError, match=r"sample 1 sum to 5 frames but it has 6 valid frames"):
        net(t, x, {**cond, "durations": short})
    with pytest.raises(ValueError, match=r"sample 2 sum to 8 frames but it has 7 valid frames"):
        net(t, x, {**cond, "durations": long})
    with pytest.raises(ValueError, match=r"cond\['durations'\] must have phone_ids' shape"):
        net(t, x, {**cond, "durations": cond["durations"][:, :2]})
    with pytest.raises(ValueError, match=r"cond\['phone_ids'\] ids must be in \[0, 9\]"):
        net(t, x, {**cond, "phone_ids": torch.full_like(cond["phone_ids"], PHONES)})
    with pytest.raises(ValueError, match=r"cond\['drop_text'\] must be a \(3,\) bool"):
        net(t, x, {**cond, "drop_text": torch.ones(2, dtype=torch.bool)})
    with pytest.raises(ValueError, match="unknown cond key"):
        net(t, x, {**cond, "drop_speaker": torch.ones(3, dtype=torch.bool)})
    with pytest.raises(ValueError, match="prior=False"):
        net.prior_mel(cond)
    with pytest.raises(ValueError, match="text_encoder_layers"):
        VoiceboxNet(**TINY, text_encoder_layers=-1)
    with pytest.raises(ValueError, match="text_encoder_kernel"):
        VoiceboxNet(**TINY, text_encoder_layers=1, text_encoder_kernel=0)


def test_module_option_errors():
    with pytest.raises(ValueError, match=r"prior_source.*prior: true"):
        _module(prior_source=True)
    with pytest.raises(ValueError, match=r"p_drop_text must be a probability in \[0, 1\]"):
        _module(p_drop_text=1.5)
    with pytest.raises(ValueError, match=r"p_drop_prompt must be a probability"):
        _module(p_drop_prompt=-0.1)
    with pytest.raises(ValueError, match=r"prior_weight must be a finite number >= 0"):
        _module(opts=OPTIONS["prior"], prior_weight=-1.0)

    class NoParts(VoiceboxNet):
        condition_parts = ()

    with pytest.raises(ValueError, match=r"p_drop_text=0.5 needs a net whose condition has the part 'text'"):
        TTSFlowModule(NoParts(**TINY), duration_dim=16, duration_layers=1, duration_heads=2, p_drop_text=0.5)


# ----------------------------------------------------------------------------------------------- the module

def _meta():
    return {"frontend": MelFrontend(n_mels=M).to_dict(), "vocab": ["<pad>", "<unk>"] + [f"p{i}" for i in range(6)],
            "mel_mean": [0.0] * M, "mel_std": [1.0] * M, "manifest": "none"}


def _module(opts: dict | None = None, net_kw: dict | None = None, **kw) -> TTSFlowModule:
    torch.manual_seed(0)
    net = VoiceboxNet(**{**TINY, "d_model": 16, "conv_pos_kernel": 3}, **(opts or {}), **(net_kw or {}))
    m = TTSFlowModule(net, duration_dim=16, duration_layers=1, duration_heads=2, **kw)
    m.set_meta(_meta())
    return m


def _batch(durs=((2, 3, 0, 4, 1), (3, 1, 2)), seed: int = 0, noise: float = 1.0):
    """A batch as :func:`datamodules.mel.collate_mel` makes it (zeros at padding): each frame's mel is its phone's
    row of a random table plus ``noise`` times a standard normal."""
    g = torch.Generator().manual_seed(seed)
    table = torch.randn(8, M, generator=g)
    B, T, P = len(durs), max(sum(d) for d in durs), max(len(d) for d in durs)
    out = {"x": torch.zeros(B, T, M), "frame_mask": torch.zeros(B, T, dtype=torch.bool),
           "phones": torch.zeros(B, T, dtype=torch.long), "phone_ids": torch.zeros(B, P, dtype=torch.long),
           "durations": torch.zeros(B, P, dtype=torch.long), "phone_mask": torch.zeros(B, P, dtype=torch.bool),
           "lengths": torch.tensor([sum(d) for d in durs])}
    for b, d in enumerate(durs):
        n, ids, dd = sum(d), torch.randint(2, 8, (len(d),), generator=g), torch.tensor(d)
        out["x"][b, :n] = table[torch.repeat_interleave(ids, dd)] + noise * torch.randn(n, M, generator=g)
        out["frame_mask"][b, :n] = True
        out["phones"][b, :n] = torch.repeat_interleave(ids, dd)
        out["phone_ids"][b, :len(d)], out["durations"][b, :len(d)], out["phone_mask"][b, :len(d)] = ids, dd, True
    return out


@pytest.mark.parametrize("name", OPTION_IDS)
def test_module_passes_the_phone_sequence(name):
    m = _module(OPTIONS[name])
    b = _batch()
    cond = m.tts_condition(b, b["x"])
    assert set(cond) == {"phones", "context", "frame_mask", "phone_ids", "durations", "phone_mask"}
    assert cond["durations"] is b["durations"] and cond["phone_ids"] is b["phone_ids"]


def test_prior_loss_by_hand():
    m = _module(OPTIONS["prior"])
    b = _batch()
    mu = torch.randn_like(b["x"])
    total, count = 0.0, 0
    for i in range(2):
        for f in range(int(b["lengths"][i])):
            total += float(((mu[i, f] - b["x"][i, f]) ** 2).sum())
            count += M
    torch.testing.assert_close(m.prior_loss(mu, b["x"], b["frame_mask"]), torch.tensor(total / count))


@pytest.mark.parametrize("name", ["prior", "all"])
def test_prior_loss_falls_when_overfitting_a_tiny_batch(name):
    m = _module(OPTIONS[name])
    b = _batch(noise=0.1)  # a mel the text predicts: the prior's loss can fall to ~0.01
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    priors = []
    for step in range(50):
        terms = m.tts_loss_terms(b, generator=torch.Generator().manual_seed(step))
        loss = m.total_loss(terms)
        opt.zero_grad()
        loss.backward()
        if step == 0:
            assert m.net.prior_head[0].weight.grad.abs().sum() > 0
            torch.testing.assert_close(loss, terms["flow"] + terms["duration"] + terms["prior"])
        opt.step()
        priors.append(float(terms["prior"].detach()))
    assert priors[-1] < 0.25 * priors[0], priors[::10]


def test_prior_source_trains_on_the_residual_with_the_real_context():
    m = _module(OPTIONS["all"], prior_source=True, prior_weight=0.5)
    b = _batch()
    seen = {}
    loss = m.loss

    def capture(x1, cond, generator=None, loss_mask=None):
        seen.update(x1=x1, cond=cond, mask=loss_mask)
        return loss(x1, cond, generator=generator, loss_mask=loss_mask)

    m.loss = capture
    terms = m.tts_loss_terms(b, generator=torch.Generator().manual_seed(0))
    mu = m.net.prior_mel(m.tts_condition(b, b["x"]))
    torch.testing.assert_close(seen["x1"], b["x"] - mu, atol=1e-6, rtol=0)
    assert not seen["x1"].requires_grad  # sg(mu)
    span = seen["mask"][..., 0]
    torch.testing.assert_close(seen["cond"]["context"], b["x"] * (~span)[..., None], atol=0, rtol=0)
    torch.testing.assert_close(m.total_loss(terms), terms["flow"] + terms["duration"] + 0.5 * terms["prior"])


def _exact_residual_velocity(c: float):
    """The FM-OT velocity of a point mass at ``c`` (every coordinate): ``u(t, z) = (c - z) / (1 - t)``."""
    def forward(t, x, cond=None, null_mask=None, r=None):
        tt = torch.as_tensor(t, dtype=x.dtype).reshape(-1, 1, 1)
        return (c - x) / (1 - tt)
    return forward


@pytest.mark.parametrize("solver", ["euler", "ancestral"])
@pytest.mark.parametrize("source", [True, False])
def test_prior_source_round_trip(solver, source):
    """With the residual's exact velocity (z = c), synthesis gives mu + c under prior_source, and c without it."""
    m = _module(OPTIONS["all"], prior_source=source).eval()
    c = 0.75
    m.net.forward = _exact_residual_velocity(c)
    prompt = Prompt(mel=torch.randn(4, M), phone_ids=[2, 3], durations=[1, 3])
    full, durs = [[2, 3, 4, 5, 6], [7, 2]], [[1, 3, 2, 0, 3], [2, 5]]
    out = m.synthesize([[4, 5, 6], [7, 2]], [prompt, None], durations=durs, guidance=1.0, steps=4, solver=solver,
                       generator=torch.Generator().manual_seed(0))
    for b in range(2):
        n, p = sum(durs[b]), len(full[b])
        cond = {"phones": torch.repeat_interleave(torch.tensor(full[b]), torch.tensor(durs[b]))[None],
                "frame_mask": torch.ones(1, n, dtype=torch.bool), "phone_ids": torch.tensor([full[b]]),
                "durations": torch.tensor([durs[b]]), "phone_mask": torch.ones(1, p, dtype=torch.bool)}
        mu = m.net.prior_mel(cond)[0]  # the sample alone: the same mu as in the padded batch
        want = (mu + c) if source else torch.full((n, M), c)
        tp = out.prompt_frames[b]
        torch.testing.assert_close(out.mels[b][tp:], want[tp:], atol=1e-5, rtol=0)
        if tp:
            assert torch.equal(out.mels[b][:tp], prompt.mel)
        assert not out.mels[b].requires_grad  # data, readable with .numpy() (gf evaluate's mel panels)
    assert out.nfe == 4


@pytest.mark.parametrize("name", OPTION_IDS)
def test_training_and_validation_steps_run(name):
    m = _module(OPTIONS[name], p_drop_text=0.3, p_drop_prompt=0.3)
    logged = {}
    m.log = lambda key, value, **kw: logged.__setitem__(key, float(value.detach()))
    b = _batch()
    loss = m.training_step(b, 0)
    assert torch.isfinite(loss)
    loss.backward()
    assert m.net.inp.weight.grad.abs().sum() > 0
    if m.net.text_encoder_layers:
        assert m.net.text_encoder.blocks[0].dwconv.weight.grad.abs().sum() > 0
    with torch.no_grad():
        m.validation_step(b, 0)
    want = {"train/loss", "train/duration_loss", "val/loss", "val/duration_loss"}
    if m.net.prior:
        want |= {"train/prior_loss", "val/prior_loss"}
    assert set(logged) == want and all(math.isfinite(v) for v in logged.values())


def test_part_dropout_draws_independent_bernoullis():
    m = _module(OPTIONS["position"], p_drop_text=0.3, p_drop_prompt=0.6)
    cond = {"phones": torch.zeros(4000, 1, dtype=torch.long)}
    out = m.draw_part_dropout(cond, torch.Generator().manual_seed(0))
    text, prompt = out["drop_text"].float(), out["drop_prompt"].float()
    assert abs(text.mean() - 0.3) < 0.03 and abs(prompt.mean() - 0.6) < 0.03
    assert abs((text * prompt).mean() - 0.18) < 0.03  # independent
    assert "drop_text" not in cond
    none = _module(OPTIONS["position"])
    assert none.draw_part_dropout(cond, torch.Generator().manual_seed(0)) is cond  # no draw at all
    always = _module(OPTIONS["position"], p_drop_text=1.0)
    seen = []
    forward = always.net.forward
    always.net.forward = lambda t, x, cond=None, null_mask=None, r=None: seen.append(cond) or forward(t, x, cond, null_mask, r)
    always.tts_losses(_batch(), generator=torch.Generator().manual_seed(0))
    assert seen[0]["drop_text"].all() and "drop_prompt" not in seen[0]


@pytest.mark.parametrize("name", ["all"])
def test_velocity_at_w0_keeps_the_padding_mask_and_synthesis_runs(name):
    m = _module(OPTIONS[name], p_drop_text=0.2).eval()
    t, x, cond = _cond([[2, 3], [1, 1, 1]])
    u = m.velocity(torch.full((2,), 0.3), x, cond, 0.0)
    assert (u[1, 3:] == 0).all()
    torch.testing.assert_close(u, m.net(0.3, x, cond, null_mask=torch.ones(2, dtype=torch.bool)), atol=0, rtol=0)
    prompt = Prompt(mel=torch.randn(3, M), phone_ids=[2, 3], durations=[2, 1])
    out = m.synthesize([[4, 5], [6]], [prompt, None], guidance=2.0, steps=2, solver="midpoint",
                       generator=torch.Generator().manual_seed(0))
    assert [mel.shape[0] for mel in out.mels] == [sum(d) for d in out.durations]
    assert all(torch.isfinite(mel).all() for mel in out.mels) and torch.equal(out.mels[0][:3], prompt.mel)


@pytest.mark.parametrize("jvp", ["func", "fd"])
def test_meanflow_with_every_option(jvp):
    m = _module(OPTIONS["all"], net_kw={"two_time": True}, prior_source=True, p_drop_text=0.3, p_drop_prompt=0.3,
                objective=MeanFlowObjective(jvp=jvp, omega=1.5))
    terms = m.tts_loss_terms(_batch(), generator=torch.Generator().manual_seed(0))
    loss = m.total_loss(terms)
    assert torch.isfinite(loss)
    loss.backward()
    assert m.net.prior_head[0].weight.grad.abs().sum() > 0
    m.eval()
    out = m.synthesize([[4, 5], [6]], steps=1, generator=torch.Generator().manual_seed(0))
    assert out.nfe == 1 and all(torch.isfinite(mel).all() for mel in out.mels)
    # part guidance reaches the two-time net through the jump sampler's wrapper; equal weights are CFG
    parts = m.synthesize([[4, 5], [6]], steps=1, guidance="parts:text=2:prompt=2",
                         generator=torch.Generator().manual_seed(0))
    cfg = m.synthesize([[4, 5], [6]], steps=1, guidance=2.0, generator=torch.Generator().manual_seed(0))
    assert parts.nfe == 1
    for a, b in zip(parts.mels, cfg.mels):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------------- guidance per part

def test_part_guidance_on_the_net_is_the_nested_formula_and_equal_weights_are_cfg():
    """parts:text=a:prompt=b on VoiceboxNet against the three fields computed one by one with the drop keys."""
    from gf.guidance import guided_velocity, parse_guidance

    net = _net(OPTIONS["all"]).eval()
    t, x, cond = _cond(DURS)
    b = x.shape[0]
    with torch.no_grad():
        u00 = net(t, x, {**cond, "drop_text": torch.ones(b, dtype=torch.bool),
                         "drop_prompt": torch.ones(b, dtype=torch.bool)})
        u10 = net(t, x, {**cond, "drop_prompt": torch.ones(b, dtype=torch.bool)})
        u11 = net(t, x, cond)
        got = guided_velocity(net, t, x, cond, parse_guidance("parts:text=2.5:prompt=1.5"))
        torch.testing.assert_close(got, u00 + 2.5 * (u10 - u00) + 1.5 * (u11 - u10), rtol=1e-4, atol=1e-5)
        cfg = guided_velocity(net, t, x, cond, 2.0)
        same = guided_velocity(net, t, x, cond, parse_guidance("parts:text=2:prompt=2"))
        torch.testing.assert_close(same, cfg, rtol=1e-4, atol=1e-5)


def test_options_that_would_be_ignored_are_refused():
    with pytest.raises(ValueError, match="text_encoder_kernel 5 .* text_encoder_layers is 0"):
        _net({"text_encoder_kernel": 5})
    with pytest.raises(ValueError, match="prior_weight 2.0 .* net has no prior"):
        _module({}, prior_weight=2.0)


def test_clip_x1_is_refused_under_prior_source():
    from gf.sampling import SampleSpec

    m = _module(OPTIONS["prior"], prior_source=True)
    with pytest.raises(ValueError, match="clip_x1 1.0 clips .* residual"):
        m.resolve_spec(SampleSpec(solver="ancestral", steps=4, clip_x1=1.0))
    m.resolve_spec(SampleSpec(solver="euler", steps=4, clip_x1=1.0))  # euler does not read clip_x1
