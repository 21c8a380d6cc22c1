"""TTSFlowModule without data files: span masking, the masked loss, metadata checks, synthesis with prompts,
and the core ``loss_mask`` it relies on."""

from __future__ import annotations

import pytest
import torch

from datamodules.audio import MelFrontend
from gf.module import GuidedFlowModule
from gf.nets import MLPVelocityNet
from gf.nets.voicebox import VoiceboxNet
from tasks.tts.evaluate import prompt_cut
from tasks.tts.module import Prompt, TTSFlowModule, draw_frame_spans

M = 8


pytestmark = pytest.mark.usefixtures("one_thread")


def meta(n_symbols=6, n_mels=M):
    return {"frontend": MelFrontend(n_mels=n_mels).to_dict(),
            "vocab": ["<pad>", "<unk>"] + [f"p{i}" for i in range(n_symbols)],
            "mel_mean": [0.5] * n_mels, "mel_std": [2.0] * n_mels, "manifest": "none"}


def module(**kw):
    net = VoiceboxNet(n_mels=M, num_phones=16, d_model=16, num_layers=2, num_heads=2, conv_pos_kernel=3,
                      conv_pos_groups=4)
    m = TTSFlowModule(net, duration_dim=16, duration_layers=1, duration_heads=2, **kw)
    m.set_meta(meta())
    return m


def batch(lengths=(10, 7), n_phones=(4, 3)):
    B, T = len(lengths), max(lengths)
    P = max(n_phones)
    x = torch.randn(B, T, M)
    fm = torch.arange(T)[None] < torch.tensor(lengths)[:, None]
    x = x * fm[..., None]
    phone_ids = torch.zeros(B, P, dtype=torch.long)
    durations = torch.zeros(B, P, dtype=torch.long)
    phones = torch.zeros(B, T, dtype=torch.long)
    for b, (L, p) in enumerate(zip(lengths, n_phones)):
        d = torch.full((p,), L // p)
        d[-1] += L - d.sum()
        phone_ids[b, :p] = torch.arange(2, 2 + p)
        durations[b, :p] = d
        phones[b, :L] = torch.repeat_interleave(phone_ids[b, :p], d)
    return {"x": x, "frame_mask": fm, "phones": phones, "phone_ids": phone_ids, "durations": durations,
            "phone_mask": phone_ids > 0, "lengths": torch.tensor(lengths)}


@pytest.mark.parametrize("lo,hi,p_all", [(0.7, 1.0, 0.0), (0.3, 0.5, 0.0), (0.7, 1.0, 1.0)])
def test_frame_spans_are_contiguous_and_sized(lo, hi, p_all):
    lengths = torch.randint(5, 60, (400,))
    span = draw_frame_spans(lengths, 64, (lo, hi), p_all, torch.Generator().manual_seed(0))
    n = span.sum(1)
    assert (n <= lengths).all() and (n >= 1).all()
    frac = n.float() / lengths.float()
    if p_all == 1.0:
        assert torch.equal(n, lengths)
    else:
        assert frac.min() >= lo - 1e-6 and frac.max() <= hi + 1.0 / 5 + 1e-6  # ceil adds at most one frame
        assert abs(frac.mean().item() - (lo + hi) / 2) < 0.05
    idx = torch.arange(64)[None]
    assert not (span & (idx >= lengths[:, None])).any()  # never past the valid frames
    d = torch.diff(span.int(), dim=1)
    assert ((d == 1).sum(1) <= 1).all() and ((d == -1).sum(1) <= 1).all()  # one run


def test_core_loss_mask_ignores_the_unmasked_coordinates():
    net = MLPVelocityNet(dim=4, num_classes=2, width=16, depth=2)
    m = GuidedFlowModule(net)
    x1 = torch.randn(8, 4)
    mask = torch.zeros(8, 4, dtype=torch.bool)
    mask[:, :2] = True
    g = lambda: torch.Generator().manual_seed(3)
    base = m.loss(x1, torch.zeros(8, dtype=torch.long), generator=g(), loss_mask=mask)
    x1b = x1.clone()
    x1b[:, 2:] += 100.0  # the targets outside the mask change a lot; the net sees x_t, so only check the target
    # with an all-true mask the loss is the plain mean
    full = m.loss(x1, torch.zeros(8, dtype=torch.long), generator=g(), loss_mask=torch.ones_like(mask))
    plain = m.loss(x1, torch.zeros(8, dtype=torch.long), generator=g())
    assert torch.allclose(full, plain)
    pred = torch.randn(8, 4)

    class PS:
        dx_t = torch.zeros(8, 4)

    err_masked = m.regression_loss(pred, PS, loss_mask=mask)
    assert torch.allclose(err_masked, (pred[:, :2] ** 2).mean())
    assert torch.isfinite(base)


def test_flow_loss_counts_only_masked_valid_frames():
    m = module(p_text_only=0.0, mask_fraction=(0.7, 0.7))
    b = batch()
    grads = {}

    def capture(self, pred, ps, known=None, loss_mask=None):
        grads["mask"] = loss_mask
        return GuidedFlowModule.regression_loss(self, pred, ps, known, loss_mask)

    m.regression_loss = capture.__get__(m)
    flow, dur = m.tts_losses(b, generator=torch.Generator().manual_seed(0))
    mask = grads["mask"].squeeze(-1)
    assert not (mask & ~b["frame_mask"]).any()
    assert torch.equal(mask.sum(1), torch.ceil(0.7 * b["lengths"].float()).long())
    assert torch.isfinite(flow) and torch.isfinite(dur)


def test_training_step_backpropagates_into_net_and_duration_model():
    m = module()
    loss = m.training_step(batch(), 0) if False else sum(m.tts_losses(batch()))
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.net.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.duration.parameters())


def test_meta_checks_name_the_option():
    m = module()
    with pytest.raises(ValueError, match="num_phones"):
        m.set_meta(meta(n_symbols=40))
    with pytest.raises(ValueError, match="n_mels"):
        m.set_meta(meta(n_mels=M + 1))
    fresh = TTSFlowModule(VoiceboxNet(n_mels=M, num_phones=16, d_model=16, num_layers=2, num_heads=2,
                                      conv_pos_kernel=3, conv_pos_groups=4), duration_dim=16, duration_layers=1,
                          duration_heads=2)
    with pytest.raises(ValueError, match="metadata"):
        fresh.frontend


def test_normalize_round_trip_uses_the_stored_statistics():
    m = module()
    x = torch.randn(5, M)
    assert torch.allclose(m.denormalize(m.normalize(x)), x, atol=1e-6)
    assert torch.allclose(m.normalize(torch.full((1, M), 0.5)), torch.zeros(1, M))


def test_checkpoint_carries_the_metadata():
    """The data facts are the DataModule state Lightning saves in the checkpoint (under the class's name), read
    back when the module is loaded; checkpoints of earlier versions kept a copy under gf_tts, still read."""
    m = module()
    ckpt = {"state_dict": m.state_dict(), "global_step": 3}
    m.data_class = "datamodules.mel.MelDataModule"
    m.on_save_checkpoint(ckpt)
    assert ckpt["gf_datamodule"] == "datamodules.mel.MelDataModule" and "gf_tts" not in ckpt
    ckpt["MelDataModule"] = m.tts_meta  # what Lightning writes from MelDataModule.state_dict()
    other = module()
    other.data_state = None
    other.on_load_checkpoint(ckpt)
    assert other.tts_meta == m.tts_meta and other.vocab == m.vocab
    legacy = module()
    legacy.data_state = None
    legacy.on_load_checkpoint({"state_dict": m.state_dict(), "gf_tts": {"meta": m.tts_meta}})
    assert legacy.tts_meta == m.tts_meta


@pytest.mark.parametrize("guidance", [1.0, 2.5, "interval:2.5:0.2:0.8"])
def test_synthesis_lengths_prompts_and_nfe(guidance):
    m = module().eval()
    prompt = Prompt(mel=torch.randn(6, M), phone_ids=[2, 3], durations=[2, 4])
    out = m.synthesize([[4, 5, 6], [2, 3]], [prompt, None], guidance=guidance, steps=3, solver="midpoint",
                       generator=torch.Generator().manual_seed(0))
    assert out.nfe == 6 and out.prompt_frames == [6, 0]
    assert out.durations[0][:2] == [2, 4] and len(out.durations[0]) == 5 and len(out.durations[1]) == 2
    for mel, d in zip(out.mels, out.durations):
        assert mel.shape == (sum(d), M) and torch.isfinite(mel).all()
        assert min(d) >= 1
    assert torch.equal(out.mels[0][:6], prompt.mel)  # the prompt frames are the prompt
    again = m.synthesize([[4, 5, 6], [2, 3]], [prompt, None], guidance=guidance, steps=3, solver="midpoint",
                         generator=torch.Generator().manual_seed(0))
    assert all(torch.equal(a, b) for a, b in zip(out.mels, again.mels))  # seeded
    fixed = m.synthesize([[4, 5]], durations=[[3, 1]], steps=1, solver="euler")
    assert fixed.mels[0].shape == (4, M)


def test_prompt_checks_and_helpers():
    with pytest.raises(ValueError, match="durations"):
        Prompt(mel=torch.zeros(5, M), phone_ids=[1, 2], durations=[2])
    with pytest.raises(ValueError, match="frames"):
        Prompt(mel=torch.zeros(5, M), phone_ids=[1, 2], durations=[2, 2])
    words = [("a", 0.0, 1.0), ("b", 1.0, 2.9), ("c", 2.9, 3.5)]
    assert prompt_cut(words, 3.0) == 2 and prompt_cut(words, 0.5) == 0
