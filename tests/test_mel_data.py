"""Speech data: the mel front-end and audio I/O, TextGrids (long and short), manifests and their malformed lines,
alignment to frames, crops and the collate, the phone vocabulary, and MelDataModule end to end on a tiny corpus
written here (splits, normalization, metadata round trip) and from webdataset tar shards."""

from __future__ import annotations

import io
import json
import os
import re
import warnings

import numpy as np
import pytest
import soundfile as sf
import torch

from datamodules.audio import MelFrontend, load_audio, save_audio
from datamodules.mel import (
    MelDataModule,
    PhoneVocab,
    Utterance,
    align_to_frames,
    collate_mel,
    crop_item,
    _crop,
    join_items,
    read_manifest,
)
from datamodules.textgrid import read_textgrid

torch.set_num_threads(int(os.environ.get("GF_NUM_THREADS", "1")))

SR = 16000
#: A small front-end for speed: 64-sample hop (250 frames / s), 20 mels.
SMALL = {"n_fft": 256, "win_length": 256, "hop_length": 64, "n_mels": 20}
FE = MelFrontend(**SMALL)
PHONES = ["AA", "B", "K", "IY", "S"]


# ==================================================================== helpers
def tone(seconds: float, freqs: tuple[float, ...], seed: int = 0) -> np.ndarray:
    """A sum of sines plus a little noise (so no mel bin sits at the log floor), float32 in [-1, 1]."""
    t = np.arange(int(round(seconds * SR))) / SR
    rng = np.random.default_rng(seed)
    y = sum(0.2 * np.sin(2 * np.pi * f * t + k) for k, f in enumerate(freqs))
    return (y + 1e-3 * rng.standard_normal(t.shape)).astype(np.float32)


def phones_for(seconds: float, k: int) -> list[list]:
    """sil, then k phones of equal length, then sil, covering [0, seconds]."""
    edges = np.linspace(0.1, seconds - 0.1, k + 1)
    out = [["sil", 0.0, 0.1]]
    out += [[PHONES[(i + k) % len(PHONES)], round(float(a), 4), round(float(b), 4)]
            for i, (a, b) in enumerate(zip(edges[:-1], edges[1:]))]
    return out + [["sil", round(seconds - 0.1, 4), seconds]]


CORPUS = [  # id, speaker, seconds, freqs, split
    ("a1", "alice", 0.9, (220.0, 440.0), "train"),
    ("a2", "alice", 1.3, (300.0,), "train"),
    ("b1", "bob", 0.7, (500.0, 1250.0), "train"),
    ("b2", "bob", 1.1, (180.0, 2000.0, 3100.0), "val"),
    ("c1", "carol", 0.8, (660.0,), "test"),
    ("c2", "carol", 1.0, (800.0, 1600.0), "train"),
]


def write_corpus(root, splits: bool = True, ext: str = "wav") -> str:
    """Six utterances (wav files + a manifest with or without splits); returns the manifest path."""
    os.makedirs(root / "wavs", exist_ok=True)
    lines = []
    for i, (uid, spk, sec, freqs, split) in enumerate(CORPUS):
        sf.write(str(root / "wavs" / f"{uid}.{ext}"), tone(sec, freqs, seed=i), SR)
        rec = {"id": uid, "audio": f"wavs/{uid}.{ext}", "text": f"utterance {uid}", "speaker": spk,
               "phones": phones_for(sec, 2 + i % 3), "lang": "en"}
        if splits:
            rec["split"] = split
        lines.append(json.dumps(rec))
    path = root / "manifest.jsonl"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def make_dm(manifest, **kw) -> MelDataModule:
    kw = {"frontend": SMALL, "batch_size": 2, "max_frames": 100, **kw}
    dm = MelDataModule(manifest=manifest, **kw)
    dm.setup("fit")
    return dm


@pytest.fixture
def corpus(tmp_path):
    return write_corpus(tmp_path)


# ==================================================================== front-end and audio
def test_mel_shapes_and_frames():
    for n in (1000, 4096, 4097, 12345):
        wav = torch.from_numpy(tone(n / SR, (440.0,)))
        m = FE.mel(wav)
        assert m.shape == (FE.num_frames(n), FE.n_mels) == (1 + n // 64, 20)
        assert m.dtype == torch.float32 and torch.isfinite(m).all()
        assert m.min() >= np.log(FE.log_floor) - 1e-5
    batch = torch.stack([torch.from_numpy(tone(0.5, (440.0,))), torch.from_numpy(tone(0.5, (880.0,)))])
    mb = FE.mel(batch)
    assert mb.shape == (2, FE.num_frames(8000), 20)
    torch.testing.assert_close(mb[1], FE.mel(batch[1]))
    # a 440 Hz tone puts its energy below a 2 kHz tone's
    lo, hi = FE.mel(torch.from_numpy(tone(0.5, (440.0,)))), FE.mel(torch.from_numpy(tone(0.5, (2000.0,))))
    assert lo.mean(0).argmax() < hi.mean(0).argmax()
    assert FE.frames_per_second == 250.0 and FE.time_to_frame(0.5) == 125 and FE.time_to_frame(0.0021) == 1
    with pytest.raises(ValueError, match="too short"):
        FE.mel(torch.zeros(100))
    # the default front-end (Vocos-style 100 mels, hop 256) against torchaudio directly
    from torchaudio.transforms import MelSpectrogram

    fe, wav = MelFrontend(), torch.from_numpy(tone(1.0, (440.0, 3000.0)))
    ref = MelSpectrogram(16000, n_fft=1024, win_length=1024, hop_length=256, f_min=0.0, f_max=8000.0, n_mels=100,
                         power=1.0, norm="slaney", mel_scale="slaney")(wav).clamp(min=1e-5).log().T
    torch.testing.assert_close(fe.mel(wav), ref)
    assert ref.shape == (fe.num_frames(16000), 100) == (63, 100) and fe.mel_filterbank().shape == (513, 100)


def test_frontend_dict_round_trip_and_errors():
    fe = MelFrontend.from_dict({"n_mels": 80, "f_max": 7600, "norm": None})
    assert MelFrontend.from_dict(fe.to_dict()) == fe and isinstance(fe.f_max, float)
    assert MelFrontend.from_dict(None) == MelFrontend()
    assert json.loads(json.dumps(fe.to_dict()))["n_mels"] == 80
    with pytest.raises(ValueError, match="'n_melz'"):
        MelFrontend.from_dict({"n_melz": 80})
    with pytest.raises(ValueError, match="Nyquist"):
        MelFrontend(f_max=12000.0)
    with pytest.raises(ValueError, match="mel_scale"):
        MelFrontend(mel_scale="log")
    with pytest.raises(ValueError, match="win_length"):
        MelFrontend(n_fft=512, win_length=1024)


def test_check_compatible_lists_every_field():
    MelFrontend().check_compatible(MelFrontend.from_dict(MelFrontend().to_dict()))
    other = MelFrontend(n_mels=80, hop_length=200, sample_rate=22050, f_max=8000.0)
    with pytest.raises(ValueError) as e:
        MelFrontend().check_compatible(other, what="vocoder")
    msg = str(e.value)
    assert "n_mels: 100 (model) vs 80 (vocoder)" in msg
    assert "hop_length: 256 (model) vs 200 (vocoder)" in msg and "sample_rate: 16000 (model) vs 22050" in msg
    assert "f_max" not in msg and "n_fft" not in msg


@pytest.mark.parametrize("suffix", [".wav", ".flac"])
def test_audio_round_trip_and_resampling(tmp_path, suffix):
    y = tone(0.5, (440.0,))
    path = tmp_path / "deep" / "dir" / f"x{suffix}"
    save_audio(path, torch.from_numpy(y), SR)
    info = sf.info(str(path))
    assert info.subtype == "PCM_16" and info.samplerate == SR and info.format == suffix[1:].upper()
    back = load_audio(path, SR)
    assert back.dtype == torch.float32 and back.shape == (len(y),)
    assert float((back - torch.from_numpy(y)).abs().max()) < 1e-4
    down = load_audio(path, 8000)
    assert abs(down.shape[0] - len(y) // 2) <= 1
    # stereo is averaged to mono
    st = tmp_path / "stereo.wav"
    sf.write(str(st), np.stack([y, 0.5 * y], axis=1), SR, subtype="FLOAT")
    torch.testing.assert_close(load_audio(st, SR), torch.from_numpy(0.75 * y))


def test_audio_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.wav"):
        load_audio(tmp_path / "nope.wav", SR)
    bad = tmp_path / "bad.wav"
    bad.write_bytes(b"not audio at all")
    with pytest.raises(ValueError, match="bad.wav"):
        load_audio(bad, SR)
    with pytest.raises(ValueError, match="x.mp3"):
        save_audio(tmp_path / "x.mp3", np.zeros(10), SR)
    with pytest.raises(ValueError, match="non-finite"):
        save_audio(tmp_path / "x.wav", np.array([0.0, np.nan]), SR)
    save_audio(tmp_path / "loud.wav", np.array([2.0, -3.0, 0.5], np.float32), SR)  # clipped, not wrapped
    np.testing.assert_allclose(sf.read(str(tmp_path / "loud.wav"))[0], [1.0, -1.0, 0.5], atol=1e-4)


# ==================================================================== TextGrid
LONG = '''File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0
xmax = 1.2
tiers? <exists>
size = 2
item []:
    item [1]:
        class = "IntervalTier"
        name = "words"
        xmin = 0
        xmax = 1.2
        intervals: size = 3
        intervals [1]:
            xmin = 0
            xmax = 0.3
            text = ""
        intervals [2]:
            xmin = 0.3
            xmax = 0.9
            text = "say ""hi"""
        intervals [3]:
            xmin = 0.9
            xmax = 1.2
            text = ""
    item [2]:
        class = "IntervalTier"
        name = "phones"
        xmin = 0
        xmax = 1.2
        intervals: size = 4
        intervals [1]:
            xmin = 0
            xmax = 0.3
            text = ""
        intervals [2]:
            xmin = 0.3
            xmax = 0.6
            text = "S"
        intervals [3]:
            xmin = 0.6
            xmax = 0.9
            text = "EY1"
        intervals [4]:
            xmin = 0.9
            xmax = 1.2
            text = "sp"
'''

SHORT = '''File type = "ooTextFile"
Object class = "TextGrid"

0
1.2
<exists>
2
"IntervalTier"
"words"
0
1.2
3
0
0.3
""
0.3
0.9
"say ""hi"""
0.9
1.2
""
"IntervalTier"
"phones"
0
1.2
4
0
0.3
""
0.3
0.6
"S"
0.6
0.9
"EY1"
0.9
1.2
"sp"
'''

EXPECTED = {
    "words": [("", 0.0, 0.3), ('say "hi"', 0.3, 0.9), ("", 0.9, 1.2)],
    "phones": [("", 0.0, 0.3), ("S", 0.3, 0.6), ("EY1", 0.6, 0.9), ("sp", 0.9, 1.2)],
}


@pytest.mark.parametrize("text,encoding", [(LONG, "utf-8"), (SHORT, "utf-8"), (LONG, "utf-16"),
                                           (SHORT, "utf-8-sig")])
def test_read_textgrid_formats(tmp_path, text, encoding):
    p = tmp_path / "u.TextGrid"
    p.write_bytes(text.encode(encoding))
    assert read_textgrid(p) == EXPECTED


def _lines(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


@pytest.mark.parametrize("fmt,old,new,match,line_of", [
    # phones interval 3 starts at 0.65 instead of 0.6: a gap
    ("long", "            xmin = 0.6\n", "            xmin = 0.65\n", "contiguous", "xmin = 0.65"),
    ("short", '"S"\n0.6\n', '"S"\n0.65\n', "contiguous", "0.65"),
    # last phone ends at 1.3 beyond the tier's xmax 1.2
    ("long", '            xmax = 1.2\n            text = "sp"', '            xmax = 1.3\n            text = "sp"',
     "beyond the tier's xmax", "xmax = 1.3"),
    ("short", '0.9\n1.2\n"sp"', '0.9\n1.3\n"sp"', "beyond the tier's xmax", "1.3"),
    # a tier beyond the grid
    ("long", "        xmax = 1.2\n        intervals: size = 4", "        xmax = 1.5\n        intervals: size = 4",
     "beyond the TextGrid's xmax", "xmax = 1.5"),
    # a missing line in the long format: the label check finds it
    ("long", '            xmax = 0.6\n            text = "S"\n', '            text = "S"\n', "expected the xmax",
     'text = "S"'),
    # an interval that ends before it starts
    ("short", '0.3\n0.6\n"S"', '0.3\n0.2\n"S"', "not after its start", "0.2"),
])
def test_read_textgrid_errors_name_file_and_line(tmp_path, fmt, old, new, match, line_of):
    base = LONG if fmt == "long" else SHORT
    assert old in base
    text = base.replace(old, new, 1)
    p = tmp_path / "bad.TextGrid"
    p.write_text(text)
    line = _lines(text, line_of) if fmt == "long" else None
    with pytest.raises(ValueError, match=match) as e:
        read_textgrid(p)
    m = re.match(r"(.+) line (\d+): ", str(e.value))
    assert m and m.group(1) == str(p)
    if line is not None:
        assert int(m.group(2)) == line
    else:  # short format: the line holds the offending value
        assert text.splitlines()[int(m.group(2)) - 1].strip() in new.split("\n")


def test_read_textgrid_other_errors(tmp_path):
    p = tmp_path / "t.TextGrid"
    p.write_text(LONG.replace('Object class = "TextGrid"', 'Object class = "Pitch"'))
    with pytest.raises(ValueError, match="line 2: not a TextGrid"):
        read_textgrid(p)
    p.write_text(SHORT[: SHORT.index('"EY1"')])
    with pytest.raises(ValueError, match="ends where"):
        read_textgrid(p)
    with pytest.raises(FileNotFoundError, match="missing.TextGrid"):
        read_textgrid(tmp_path / "missing.TextGrid")


# ==================================================================== manifest
def _manifest(tmp_path, recs: list) -> str:
    (tmp_path / "a.wav").write_bytes(b"")  # existence is all read_manifest checks
    p = tmp_path / "manifest.jsonl"
    p.write_text("\n".join(r if isinstance(r, str) else json.dumps(r) for r in recs) + "\n")
    return str(p)


GOOD = {"id": "u1", "audio": "a.wav", "text": "hi", "speaker": "s", "phones": [["sil", 0, 0.1], ["HH", 0.1, 0.3]]}


def test_read_manifest_fields(tmp_path):
    rec2 = {**GOOD, "id": 7, "speaker": 1034, "words": [["", 0, 0.1], ["hi", 0.1, 0.3]], "split": "val",
            "lang": "en", "phones": [["", 0, 0.1], ["HH", 0.1, 0.3]]}
    absolute = {**GOOD, "id": "u3", "audio": str(tmp_path / "a.wav")}
    path = _manifest(tmp_path, [GOOD, "", rec2, absolute])
    u1, u2, u3 = read_manifest(path)
    assert isinstance(u1, Utterance) and u1.audio == str(tmp_path / "a.wav") == u3.audio
    assert u1.phones == [("sil", 0.0, 0.1), ("HH", 0.1, 0.3)] and u1.words is None and u1.split is None
    assert u2.id == "7" and u2.speaker == "1034" and u2.split == "val" and u2.extra == {"lang": "en"}
    assert u2.phones[0][0] == "sil" and u2.words == [("hi", 0.1, 0.3)]


@pytest.mark.parametrize("bad,match,exc", [
    ('{"id": "u2", "audio": "a.wav",', "not valid JSON", ValueError),
    ({k: v for k, v in GOOD.items() if k != "speaker"}, "missing key 'speaker'", ValueError),
    ({k: v for k, v in GOOD.items() if k != "phones"}, "missing key 'phones'.*textgrid_dir", ValueError),
    ({**GOOD, "phones": [["sil", 0, 0.2], ["HH", 0.1, 0.3]]}, "must not overlap", ValueError),
    ({**GOOD, "phones": [["sil", 0, 0.2], ["HH", 0.3, 0.25]]}, "times must increase", ValueError),
    ({**GOOD, "phones": [["sil", -0.1, 0.2]]}, "negative", ValueError),
    ({**GOOD, "phones": [["sil", 0, "x"]]}, "finite number", ValueError),
    ({**GOOD, "phones": []}, "'phones' is empty", ValueError),
    ({**GOOD, "split": "dev"}, "'split' must be one of", ValueError),
    ({**GOOD, "id": "u1"}, "already appears on line 1", ValueError),
    ({**GOOD, "id": "u2", "audio": "missing.wav"}, "missing.wav not found", FileNotFoundError),
    ("[1, 2]", "expected a JSON object", ValueError),
])
def test_read_manifest_errors_name_file_and_line(tmp_path, bad, match, exc):
    path = _manifest(tmp_path, [GOOD, "", bad])
    with pytest.raises(exc, match=match) as e:
        read_manifest(path)
    assert str(e.value).startswith(f"{path} line 3: ")


def test_read_manifest_textgrid_dir(tmp_path):
    tg = tmp_path / "tg"
    tg.mkdir()
    (tg / "u1.TextGrid").write_text(LONG.replace('"phones"', '"spk - phones"'))  # MFA multi-speaker names
    rec = {k: v for k, v in GOOD.items() if k != "phones"}
    path = _manifest(tmp_path, [rec, {**rec, "id": "u2"}])
    with pytest.raises(FileNotFoundError, match=r"line 2: .*u2\.TextGrid"):
        read_manifest(path, textgrid_dir=str(tg))
    path = _manifest(tmp_path, [rec])
    (u,) = read_manifest(path, textgrid_dir=str(tg))
    assert u.phones == [("sil", 0.0, 0.3), ("S", 0.3, 0.6), ("EY1", 0.6, 0.9), ("sp", 0.9, 1.2)]
    assert u.words == [('say "hi"', 0.3, 0.9)]


# ==================================================================== frames, vocab, crops, collate
@pytest.mark.parametrize("phones,num_frames,expected", [
    ([("a", 0.0, 0.1), ("b", 0.1, 0.3), ("c", 0.3, 0.4)], 101, [25, 50, 26]),  # 250 frames / s
    ([("a", 0.05, 0.1), ("b", 0.1, 0.4)], 100, [25, 75]),  # a leading gap goes to the first phone
    ([("a", 0.0, 0.1), ("b", 0.1, 0.101), ("c", 0.101, 0.4)], 100, [25, 0, 75]),  # a zero-frame phone
    ([("a", 0.0, 0.2), ("b", 0.2, 0.45)], 100, [50, 50]),  # alignment 0.05 s past the audio: clipped
])
def test_align_to_frames(phones, num_frames, expected):
    d = align_to_frames(phones, num_frames, FE)
    assert d.dtype == np.int64 and d.tolist() == expected and d.sum() == num_frames and (d >= 0).all()


def test_align_to_frames_refuses_short_audio():
    with pytest.raises(ValueError, match="utt9.*ends at 0.600"):
        align_to_frames([("a", 0.0, 0.6)], 100, FE, name="utt9")


def test_phone_vocab():
    v = PhoneVocab.build([["S", "AA", "sil"], ["B", "AA"]])
    assert v.symbols == ["AA", "B", "S", "sil"] and len(v) == 6
    assert v.to_list() == ["<pad>", "<unk>", "AA", "B", "S", "sil"] and len(v.to_list()) == len(v)
    assert v.encode(["sil", "AA", "ZH", "ZH"]) == [5, 2, PhoneVocab.UNK, PhoneVocab.UNK]
    assert v.unknown == {"ZH": 2}
    with pytest.raises(KeyError, match="'ZH'"):
        v.encode(["AA", "ZH"], strict=True)
    assert v.decode([0, 1, 4]) == ["<pad>", "<unk>", "S"]
    assert PhoneVocab.from_list(v.to_list()) == v == PhoneVocab.from_list(v.symbols) and PhoneVocab.PAD == 0
    assert all(v.encode([s]) == [i] for i, s in enumerate(v.to_list()) if i >= 2)
    with pytest.raises(ValueError, match="twice"):
        PhoneVocab(["A", "A"])


def _item(durs: list[int], M: int = 3, uid: str = "u") -> dict:
    T = sum(durs)
    return {"x": torch.randn(T, M), "phone_ids": torch.arange(2, 2 + len(durs)), "durations": torch.tensor(durs),
            "id": uid, "text": "t", "speaker": "s"}


@pytest.mark.parametrize("durs,start,length,ids,kept", [
    ([4, 3, 5], 0, 12, [2, 3, 4], [4, 3, 5]),
    ([4, 3, 5], 2, 6, [2, 3, 4], [2, 3, 1]),
    ([4, 3, 5], 4, 3, [3], [3]),
    ([4, 0, 3, 5], 4, 5, [3, 4, 5], [0, 3, 2]),  # a zero-length phone on the window's edge is kept
    ([4, 3, 0], 5, 2, [3, 4], [2, 0]),
])
def test_crop_item(durs, start, length, ids, kept):
    it = _item(durs)
    c = crop_item(it, start, length)
    assert c["phone_ids"].tolist() == ids and c["durations"].tolist() == kept
    assert int(c["durations"].sum()) == length == c["x"].shape[0]
    torch.testing.assert_close(c["x"], it["x"][start:start + length])
    with pytest.raises(ValueError, match="outside"):
        crop_item(it, start, sum(durs) + 1)


def test_collate_masks_and_padding():
    items = [_item([2, 3], uid="a"), _item([1, 1, 1, 4], uid="b"), _item([5], uid="c")]
    b = collate_mel(items)
    assert b["x"].shape == (3, 7, 3) and b["phone_ids"].shape == (3, 4)
    assert b["lengths"].tolist() == [5, 7, 5] and b["id"] == ["a", "b", "c"]
    assert (b["durations"].sum(1) == b["lengths"]).all()
    assert (b["frame_mask"].sum(1) == b["lengths"]).all() and (b["phone_mask"].sum(1) == torch.tensor([2, 4, 1])).all()
    assert (b["x"][~b["frame_mask"]] == 0).all() and (b["phones"][~b["frame_mask"]] == 0).all()
    assert (b["phone_ids"][~b["phone_mask"]] == 0).all() and (b["durations"][~b["phone_mask"]] == 0).all()
    assert b["phones"][0, :5].tolist() == [2, 2, 3, 3, 3] and b["phones"][1].tolist() == [2, 3, 4, 5, 5, 5, 5]
    torch.testing.assert_close(b["x"][1], items[1]["x"])
    with pytest.raises(ValueError, match="'bad'.*sum to 4"):
        collate_mel([{**_item([2, 3], uid="bad"), "durations": torch.tensor([2, 2])}])


# ==================================================================== the data module
def test_datamodule_end_to_end(corpus):
    dm = make_dm(corpus)
    assert [u.id for u in dm.utterances("train")] == ["a1", "a2", "b1", "c2"]
    assert [u.id for u in dm.utterances("val")] == ["b2"] and [u.id for u in dm.utterances("test")] == ["c1"]
    assert dm.vocab.symbols == sorted({p[0] for u in dm.utterances("train") for p in u.phones})
    assert dm.metadata()["vocab"] == ["<pad>", "<unk>", *dm.vocab.symbols]
    for u in dm.utterances("train") + dm.utterances("test"):  # whole items: frames match the audio
        it = dm.load_item(u)
        n = sf.info(u.audio).frames
        assert it["x"].shape == (dm.frontend.num_frames(n), 20) and int(it["durations"].sum()) == it["x"].shape[0]
        assert it["phone_ids"].tolist() == dm.vocab.encode(u.symbols)
    torch.manual_seed(0)
    seen = 0
    for batch in dm.train_dataloader():
        B, T, M = batch["x"].shape
        assert B == 2 and M == 20 and T <= 100 and batch["frame_mask"].shape == (B, T)
        assert (batch["lengths"] == 100).all()  # every utterance is longer than max_frames: all cropped
        assert (batch["durations"].sum(1) == batch["lengths"]).all()
        assert (batch["phones"][batch["frame_mask"]] >= 2).all()
        seen += B
    assert seen == 4
    (vb,) = list(dm.val_dataloader())
    it = dm.load_item(dm.utterances("val")[0])
    torch.testing.assert_close(vb["x"][0], it["x"][:100])  # val: the first max_frames
    assert vb["id"] == ["b2"] and int(vb["durations"].sum()) == 100
    # denormalize inverts normalize
    mel = dm.features.log_mel(dm.utterances("train")[0])
    torch.testing.assert_close(dm.denormalize(dm.normalize(mel)), mel)


def test_join_items_keeps_durations_equal_to_frames():
    a, b = _item([4, 3], uid="a"), _item([2, 5, 1], uid="b")
    j = join_items([a, b])
    assert j["x"].shape[0] == 15 and int(j["durations"].sum()) == 15
    assert j["phone_ids"].tolist() == a["phone_ids"].tolist() + b["phone_ids"].tolist()
    assert j["id"] == "a+b" and j["text"] == "t t" and j["speaker"] == "s"
    torch.testing.assert_close(j["x"][7:], b["x"])
    assert join_items([a]) is a
    with pytest.raises(ValueError, match="at least one"):
        join_items([])


def test_datamodule_join_joins_one_speakers_utterances_then_crops(corpus):
    whole = make_dm(corpus, max_frames=10_000)
    frames = {u.id: whole.load_item(u)["x"].shape[0] for u in whole.utterances("train")}
    dm = make_dm(corpus, max_frames=10_000, join=3)
    ds = dm.train_dataloader().dataset
    items = {ds.utterances[i].id: ds[i] for i in range(len(ds))}
    # alice has two training utterances: each item is both (no repeats), the other speakers' are alone
    assert items["a1"]["id"] == "a1+a2" and items["a2"]["id"] == "a2+a1"
    assert items["a1"]["x"].shape[0] == frames["a1"] + frames["a2"]
    assert items["b1"]["id"] == "b1" and items["c2"]["id"] == "c2"
    assert all(int(it["durations"].sum()) == it["x"].shape[0] for it in items.values())
    # joining stops once an item has max_frames, and the crop brings it to max_frames
    short = make_dm(corpus, max_frames=frames["a1"] - 5, join=3).train_dataloader().dataset
    it = short[0]
    assert it["x"].shape[0] == frames["a1"] - 5 and int(it["durations"].sum()) == it["x"].shape[0]
    assert short[0]["x"].equal(it["x"])  # a function of the seed, the epoch and the index
    (vb,) = list(dm.val_dataloader())
    assert vb["id"] == ["b2"]  # validation is never joined
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="join must be an integer >= 1"):
            MelDataModule(manifest=corpus, frontend=SMALL, join=bad)


def test_crop_lengths_are_drawn_from_min_frames_to_max_frames():
    item = _item([30] * 10, uid="long")  # 300 frames
    g = torch.Generator().manual_seed(0)
    lengths = [_crop(item, 200, "random", g, min_frames=50)["x"].shape[0] for _ in range(400)]
    assert min(lengths) >= 50 and max(lengths) <= 200
    assert min(lengths) < 80 and max(lengths) > 170 and len(set(lengths)) > 50  # spread over the range
    for n in (50, 120, 200):
        c = _crop(item, 200, "random", torch.Generator().manual_seed(n), min_frames=50)
        assert int(c["durations"].sum()) == c["x"].shape[0]
    # without min_frames (or min_frames = max_frames) every crop is max_frames; a short item is kept whole
    assert {_crop(item, 200, "random", g)["x"].shape[0] for _ in range(20)} == {200}
    assert {_crop(item, 200, "random", g, min_frames=200)["x"].shape[0] for _ in range(20)} == {200}
    short = _item([10, 10], uid="short")
    assert _crop(short, 200, "random", g, min_frames=50) is short
    # "first" (validation) ignores min_frames
    assert _crop(item, 200, "first", g, min_frames=50)["x"].shape[0] == 200


def test_datamodule_min_frames_spreads_training_crops_only(corpus):
    whole = make_dm(corpus, max_frames=10_000, join=3)
    joined = whole.train_dataloader().dataset
    longest = max(joined[i]["x"].shape[0] for i in range(len(joined)))
    dm = make_dm(corpus, max_frames=longest, join=3, min_frames=8)
    ds = dm.train_dataloader().dataset
    assert ds.min_frames == 8
    got = [ds[i]["x"].shape[0] for i in range(len(ds))]
    assert all(8 <= n <= longest for n in got) and len(set(got)) > 1
    assert got == [ds[i]["x"].shape[0] for i in range(len(ds))]  # a function of the seed, the epoch and the index
    (vb,) = list(dm.val_dataloader())
    (vw,) = list(make_dm(corpus, max_frames=longest, join=3).val_dataloader())
    assert vb["lengths"].tolist() == vw["lengths"].tolist()  # validation keeps its first max_frames
    for bad in (0, 1.5, True, longest + 1):
        with pytest.raises(ValueError, match="min_frames must be null or an integer"):
            MelDataModule(manifest=corpus, frontend=SMALL, max_frames=longest, min_frames=bad)


def test_datamodule_normalization_stats(corpus):
    dm = make_dm(corpus)
    x = torch.cat([dm.load_item(u)["x"] for u in dm.utterances("train")])
    assert dm.metadata()["stats_frames"] == x.shape[0]
    torch.testing.assert_close(x.mean(0), torch.zeros(20), atol=1e-4, rtol=0)
    torch.testing.assert_close(x.std(0, unbiased=False), torch.ones(20), atol=1e-3, rtol=0)
    # stats from a subset
    dm2 = make_dm(corpus, stats_utterances=2)
    assert dm2.metadata()["stats_utterances"] == 2 and not torch.allclose(dm2.mel_mean, dm.mel_mean)


def test_datamodule_val_fraction_and_heldout(tmp_path):
    manifest = write_corpus(tmp_path, splits=False)
    dm = make_dm(manifest, val_fraction=0.25, heldout_speakers=["carol"], seed=3)
    tr, va, te = (dm.utterances(s) for s in ("train", "val", "test"))
    assert sorted(u.id for u in te) == ["c1", "c2"] and len(va) == 1 and len(tr) == 3
    assert {u.id for u in tr + va} == {"a1", "a2", "b1", "b2"}
    meta = dm.metadata()
    assert meta["speakers_test"] == ["carol"] and "carol" not in meta["speakers_train"] and meta["num_train"] == 3
    again = make_dm(manifest, val_fraction=0.25, heldout_speakers=["carol"], seed=3)
    assert [u.id for u in again.utterances("val")] == [u.id for u in va]
    # with splits, heldout speakers move to test as well
    dm = make_dm(write_corpus(tmp_path / "s"), heldout_speakers=["bob"])
    assert sorted(u.id for u in dm.utterances("test")) == ["b1", "b2", "c1"] and dm.utterances("val") == []
    assert dm.val_dataloader() == []


def test_datamodule_errors(tmp_path, corpus):
    with pytest.raises(ValueError, match="exactly one"):
        MelDataModule()
    with pytest.raises(ValueError, match="batch_size"):
        MelDataModule(manifest=corpus, batch_size=0)
    with pytest.raises(ValueError, match="'hop'"):
        MelDataModule(manifest=corpus, frontend={"hop": 64})
    with pytest.raises(ValueError, match="fewer than batch_size"):
        make_dm(corpus, batch_size=8).train_dataloader()
    lines = open(corpus).read().splitlines()
    rec = json.loads(lines[2])
    del rec["split"]
    lines[2] = json.dumps(rec)
    (tmp_path / "mixed.jsonl").write_text("\n".join(lines))
    with pytest.raises(ValueError, match="'b1' has no 'split'"):
        make_dm(str(tmp_path / "mixed.jsonl"))
    # an alignment longer than its audio
    rec = json.loads(lines[0])
    rec["phones"][-1][2] = 2.0
    (tmp_path / "long.jsonl").write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="'a1'.*ends at 2.000"):
        make_dm(str(tmp_path / "long.jsonl"), batch_size=1)


def test_metadata_state_dict_round_trip(corpus):
    dm = make_dm(corpus)
    meta = dm.state_dict()
    assert meta == json.loads(json.dumps(meta))
    assert set(meta) >= {"frontend", "vocab", "mel_mean", "mel_std", "manifest", "num_train", "speakers_train",
                         "speakers_test"}
    assert meta["manifest"] == os.path.abspath(corpus) and meta["num_train"] == 4
    assert meta["speakers_train"] == ["alice", "bob", "carol"] and meta["speakers_test"] == ["carol"]
    assert len(meta["mel_mean"]) == len(meta["mel_std"]) == 20 and meta["frontend"]["hop_length"] == 64
    # restore before setup, without the data's front-end option: the checkpoint's front-end is used
    fresh = MelDataModule(manifest=corpus, max_frames=100)
    assert fresh.state_dict() == {}
    fresh.load_state_dict(meta)
    assert fresh.frontend == dm.frontend and fresh.vocab == dm.vocab and fresh.metadata() == meta
    torch.testing.assert_close(fresh.mel_mean, dm.mel_mean)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fresh.setup()  # the same data: no warnings
    assert fresh.metadata() == meta
    # after setup: another front-end is an error, another vocabulary a warning (the checkpoint's wins)
    other = dict(meta, frontend={**meta["frontend"], "n_mels": 40})
    with pytest.raises(ValueError, match="n_mels: 40 \\(model\\) vs 20 \\(data\\)"):
        dm.load_state_dict(other)
    with pytest.warns(UserWarning, match="vocabulary"):
        dm.load_state_dict(dict(meta, vocab=meta["vocab"][:-1]))
    assert dm.vocab.to_list() == meta["vocab"][:-1]
    with pytest.raises(ValueError, match="n_mels"):
        MelDataModule(manifest=corpus, frontend={"n_mels": 40}).load_state_dict(meta)


# ==================================================================== shards
def write_shards(root, ext: str) -> str:
    import webdataset as wds

    os.makedirs(root, exist_ok=True)
    for s in range(2):
        with wds.TarWriter(str(root / f"train-{s:06d}.tar")) as w:
            for i, (uid, spk, sec, freqs, _) in list(enumerate(CORPUS))[3 * s: 3 * s + 3]:
                buf = io.BytesIO()
                sf.write(buf, tone(sec, freqs, seed=i), SR, format=ext.upper())
                rec = {"id": uid, "text": f"utterance {uid}", "speaker": spk, "phones": phones_for(sec, 2 + i % 3)}
                w.write({"__key__": uid, ext: buf.getvalue(), "json": json.dumps(rec).encode()})
    return str(root / "train-{000000..000001}.tar")


@pytest.mark.parametrize("ext", ["flac", "wav"])
def test_datamodule_shards(tmp_path, ext):
    shards = write_shards(tmp_path / "shards", ext)
    dm = MelDataModule(shards=shards, val_shards=shards.replace("{000000..000001}", "000001"), frontend=SMALL,
                       batch_size=2, max_frames=100, heldout_speakers=["carol"], stats_utterances=4)
    dm.setup("fit")
    meta = dm.metadata()
    assert meta["num_train"] == 6 and meta["num_val"] == 3 and meta["stats_utterances"] == 4
    assert meta["speakers_train"] == ["alice", "bob"] and meta["speakers_test"] == ["carol"]
    assert meta["manifest"] is None and meta["shards"] == shards
    batches = list(dm.train_dataloader())
    ids = sorted(i for b in batches for i in b["id"])
    assert ids == ["a1", "a2", "b1", "b2"]  # carol's are held out
    for b in batches:
        assert b["x"].shape[0] == 2 and (b["durations"].sum(1) == b["lengths"]).all()
        assert (b["x"][~b["frame_mask"]] == 0).all()
    val = list(dm.val_dataloader())
    assert sorted(i for b in val for i in b["id"]) == ["b2", "c1", "c2"]
    # the same audio and alignment as a manifest corpus gives the same items
    manifest = write_corpus(tmp_path / "m", ext=ext)
    mdm = make_dm(manifest)
    mdm.features.mean, mdm.features.std, mdm.features.vocab = dm.mel_mean, dm.mel_std, dm.vocab
    b2 = next(x for b in val for x, i in zip(b["x"], b["id"]) if i == "b2")
    u = next(u for u in mdm.utterances("val") if u.id == "b2")
    torch.testing.assert_close(b2[:100], mdm.load_item(u)["x"][:100], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="reads shards"):
        dm.utterances("test")


def test_shard_sample_errors(tmp_path):
    import webdataset as wds

    os.makedirs(tmp_path / "s")
    with wds.TarWriter(str(tmp_path / "s" / "bad-000000.tar")) as w:
        w.write({"__key__": "x1", "json": json.dumps({"id": "x1", "text": "", "speaker": "s",
                                                      "phones": [["a", 0, 0.1]]}).encode(), "txt": b"hi"})
    dm = MelDataModule(shards=str(tmp_path / "s" / "bad-000000.tar"), frontend=SMALL)
    with pytest.raises(ValueError, match=r"bad-000000\.tar sample 'x1': a sample needs 'flac' or 'wav'"):
        dm.setup()


def test_shards_split_by_worker(tmp_path):
    shards = write_shards(tmp_path / "shards", "flac")
    dm = MelDataModule(shards=shards, frontend=SMALL, batch_size=1, max_frames=50, num_workers=2, shuffle_buffer=0)
    dm.setup()
    ids = [i for b in dm.train_dataloader() for i in b["id"]]
    assert sorted(ids) == sorted(u[0] for u in CORPUS)  # each sample once: the two workers read one shard each
