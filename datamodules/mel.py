"""Speech data for flow-matching TTS (Voicebox-style): log-mel frames with frame-aligned phones.

**Manifest.** JSON lines, one utterance a line::

    {"id": "spk1_003", "audio": "wavs/spk1_003.flac", "text": "hello world", "speaker": "spk1",
     "phones": [["sil", 0.0, 0.21], ["HH", 0.21, 0.28], ...], "words": [["hello", 0.21, 0.52], ...],
     "split": "train"}

``audio`` is relative to the manifest's folder (or absolute); ``words`` and ``split`` (train / val / test) are
optional, other keys are kept in :attr:`Utterance.extra`. Blank lines are skipped. ``id`` and ``speaker`` may
be JSON numbers (LibriTTS-style ids) and are kept as strings. Phones have ``0 <= start < end`` and do not
overlap (``start_i >= end_{i-1}`` within 0.1 ms). Without ``phones`` a ``textgrid_dir`` gives them: the
Montreal Forced Aligner TextGrid ``{textgrid_dir}/{id}.TextGrid`` (a path relative to the working directory,
like every path option), tier ``phones`` (or MFA's multi-speaker ``"<speaker> - phones"``). Silence: an empty
label ``""`` becomes the symbol ``"sil"``; ``sil`` / ``sp`` / ``spn`` keep their own labels (so the model can
tell a pause from a spoken-noise token); the same mapping applies to ``""`` in a manifest's phones. Words come
from the record, else the TextGrid's ``words`` tier, without its empty (silence) intervals.

**Frames.** Phone ``i`` starting at ``s_i`` seconds gets the frame boundary ``b_i = round(s_i * sr / hop)``,
with ``b_0 = 0`` and ``b_P = T`` (the mel's frames), so ``d_i = b_{i+1} - b_i >= 0`` and ``sum d = T``: a gap
before a phone is absorbed by the phone before it (leading and trailing silence by the first and last phone),
so manifests should label silences, as MFA does. An alignment that runs more than ``MAX_OVERRUN_S`` past the
audio is an error (the wrong audio for the alignment); less is rounding and resampling.

**Splits.** A manifest with ``split`` fields uses them (then every line needs one); without, a seeded
``val_fraction`` of the utterances of the speakers not in ``heldout_speakers`` is validation, the rest train.
Heldout speakers' utterances always go to test (also when the manifest has splits): zero-shot speakers.

**Normalization.** Per mel bin, ``x = (log_mel - mean) / std`` with the mean and (population) std over all
frames of up to ``stats_utterances`` training utterances (a seeded subset when there are more; with shards the
first ones of the train shards), ``std`` floored at ``STD_FLOOR``.

**Batches** (:func:`collate_mel`): ``x`` (B, T, M) normalized log-mel, zero at padding; ``frame_mask`` (B, T);
``phones`` (B, T) frame-aligned ids (PAD at padding); ``phone_ids`` / ``durations`` / ``phone_mask`` (B, P);
``lengths`` (B,); ``id`` / ``text`` / ``speaker`` lists. Training crops a random window of ``max_frames``
frames (``min_frames``: of a length drawn from ``[min_frames, max_frames]``), validation its first
``max_frames``; a crop keeps the phones that overlap it (and zero-length phones
on or inside its edges), durations clipped to it, so ``durations.sum(1) == lengths`` always. ``text`` stays
the whole utterance's.

**Shards.** ``shards="dir/train-{000000..000003}.tar"``: webdataset samples ``{key}.flac`` or ``{key}.wav``
plus ``{key}.json`` (the manifest record without ``audio``; keys must not contain dots, webdataset splits
the extension at the first one), split by rank and then by DataLoader worker (give at least
``world_size x num_workers`` shards), with a fixed training epoch of ``epoch_samples`` samples over all
ranks (default: the train shards' samples, heldout speakers not counted), so every rank steps
``epoch_samples // (world_size x batch_size)`` batches (:mod:`datamodules.shards`); a truncated or non-tar
shard is an error that names it. The ``split`` field of shard records is ignored (the shard set is the
split); heldout speakers are filtered out of the train shards. Vocabulary and statistics come from the first
``stats_utterances`` training samples (a phone first seen later maps to UNK, counted in ``vocab.unknown``).
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch
from lightning.pytorch import LightningDataModule
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from datamodules.audio import MelFrontend, load_audio
from datamodules.shards import ShardLoader, read_shard, shard_loader, shard_urls
from datamodules.shards import count_shard_samples as _count_shards
from datamodules.loaders import SeededAugmentation, train_loader
from datamodules.textgrid import read_textgrid

SPLITS = ("train", "val", "test")
REQUIRED_KEYS = ("id", "audio", "text", "speaker")
#: Labels that mean silence / non-speech and are kept as they are ("" becomes "sil").
SILENCE_LABELS = ("sil", "sp", "spn")
#: Seconds an alignment may overlap the previous interval (float rounding in aligner output).
OVERLAP_TOLERANCE = 1e-4
#: Seconds an alignment may run past the audio's frames before :func:`align_to_frames` refuses it.
MAX_OVERRUN_S = 0.1
#: Floor of the per-bin std of the log-mel normalization (a bin constant in the data must not blow up).
STD_FLOOR = 1e-2
AUDIO_KEYS = ("flac", "wav")


@dataclass
class Utterance:
    """One manifest line; ``audio`` is the resolved absolute path (for a shard sample, ``"<url>#<key>.<ext>"``)."""

    id: str
    audio: str
    text: str
    speaker: str
    phones: list[tuple[str, float, float]]
    words: list[tuple[str, float, float]] | None = None
    split: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def symbols(self) -> list[str]:
        return [p[0] for p in self.phones]


# ==================================================================== manifest
def _intervals(value: Any, key: str, where: str, drop_empty: bool) -> list[tuple[str, float, float]]:
    """``[[label, start, end], ...]`` checked: numbers, ``0 <= start < end``, no overlap with the previous one."""
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"{where}: {key!r} must be a list of [label, start_s, end_s], got {type(value).__name__}")
    out: list[tuple[str, float, float]] = []
    prev_end, prev_i = -math.inf, 0
    for i, item in enumerate(value):
        if not isinstance(item, (list, tuple)) or len(item) != 3:
            raise ValueError(f"{where}: {key}[{i}] must be [label, start_s, end_s], got {item!r}")
        label, start, end = item
        if not isinstance(label, str):
            raise ValueError(f"{where}: {key}[{i}] has label {label!r}; expected a string")
        for v in (start, end):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{where}: {key}[{i}] {item!r} has a time {v!r} that is not a finite number")
        start, end = float(start), float(end)
        if start < 0:
            raise ValueError(f"{where}: {key}[{i}] {item!r} starts at a negative time {start}")
        if not end > start:
            raise ValueError(f"{where}: {key}[{i}] {item!r} ends at {end}, not after its start {start} "
                             "(times must increase)")
        if start < prev_end - OVERLAP_TOLERANCE:
            raise ValueError(f"{where}: {key}[{i}] {item!r} starts at {start}, before {key}[{prev_i}] ends at "
                             f"{prev_end} ({key} must not overlap and must be in time order)")
        prev_end, prev_i = end, i
        label = label.strip()
        if not label:
            if drop_empty:
                continue
            label = "sil"
        out.append((label, start, end))
    return out


def _tier(tiers: dict[str, list], name: str, path: str, required: bool) -> list | None:
    if name in tiers:
        return tiers[name]
    suffixed = [k for k in tiers if k.endswith(f" - {name}")]  # MFA multi-speaker: "<speaker> - phones"
    if len(suffixed) == 1:
        return tiers[suffixed[0]]
    if required:
        raise ValueError(f"{path}: no {name!r} tier (tiers: {', '.join(map(repr, tiers)) or 'none'})")
    return None


def parse_record(rec: Any, where: str, base_dir: str | None = None, textgrid_dir: str | None = None,
                 audio: str | None = None) -> Utterance:
    """One manifest record as an :class:`Utterance`; errors start with ``where`` (``"<manifest> line 7"``).

    ``audio`` given (a shard sample) replaces the record's ``audio`` key, which is then not needed; else the
    record's ``audio`` is resolved against ``base_dir`` and must exist.
    """
    if not isinstance(rec, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(rec).__name__}")
    needed = [k for k in REQUIRED_KEYS if not (audio is not None and k == "audio")]
    for k in needed:
        if k not in rec:
            raise ValueError(f"{where}: missing key {k!r} (a record needs {', '.join(needed)} and phones)")
    for k in ("id", "speaker"):
        v = rec[k]
        if isinstance(v, bool) or not isinstance(v, (str, int)) or (isinstance(v, str) and not v.strip()):
            raise ValueError(f"{where}: {k!r} must be a non-empty string, got {v!r}")
    if not isinstance(rec["text"], str):
        raise ValueError(f"{where}: 'text' must be a string, got {type(rec['text']).__name__}")
    uid, speaker = str(rec["id"]), str(rec["speaker"])

    tg = None
    if "phones" in rec:
        phones = _intervals(rec["phones"], "phones", where, drop_empty=False)
    elif textgrid_dir is not None:
        tg_path = os.path.join(os.path.expanduser(textgrid_dir), f"{uid}.TextGrid")
        if not os.path.isfile(tg_path):
            raise FileNotFoundError(f"{where}: no 'phones' and no TextGrid {tg_path} for id {uid!r}")
        tg = read_textgrid(tg_path)
        phones = _intervals([list(p) for p in _tier(tg, "phones", tg_path, True)], "phones", tg_path, False)
    else:
        raise ValueError(f"{where}: missing key 'phones' (give the phone alignment, or the option textgrid_dir "
                         "for Montreal Forced Aligner TextGrids)")
    if not phones:
        raise ValueError(f"{where}: 'phones' is empty")

    words = None
    if rec.get("words") is not None:
        words = _intervals(rec["words"], "words", where, drop_empty=True)
    elif tg is not None:
        tier = _tier(tg, "words", where, False)
        if tier is not None:
            words = _intervals([list(w) for w in tier], "words", where, drop_empty=True)

    split = rec.get("split")
    if audio is None and split is not None and split not in SPLITS:
        raise ValueError(f"{where}: 'split' must be one of {', '.join(SPLITS)}, got {split!r}")

    if audio is None:
        a = rec["audio"]
        if not isinstance(a, str) or not a:
            raise ValueError(f"{where}: 'audio' must be a path, got {a!r}")
        a = os.path.expanduser(a)
        path = a if os.path.isabs(a) else os.path.join(base_dir or ".", a)
        path = os.path.abspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{where}: audio file {path} not found (audio paths are relative to the "
                                    "manifest's folder)")
    else:
        path = audio
    extra = {k: v for k, v in rec.items() if k not in (*REQUIRED_KEYS, "phones", "words", "split")}
    return Utterance(id=uid, audio=path, text=rec["text"], speaker=speaker, phones=phones, words=words,
                     split=split if isinstance(split, str) else None, extra=extra)


def read_manifest(path: str | os.PathLike, textgrid_dir: str | None = None) -> list[Utterance]:
    """The utterances of a JSON-lines manifest (module docstring); every error names the file and the line."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        folder = os.path.dirname(path) or "."
        raise FileNotFoundError(
            f"{path}: no such manifest file. Make an eSpeak NG corpus here with `python tools/make_tts_corpus.py "
            f"--out {folder}` (it writes {os.path.join(folder, 'manifest.jsonl')} and the audio; about 5 minutes on 2 "
            "cores), or write a JSON-lines manifest of real speech (LibriSpeech / LibriTTS with Montreal Forced "
            "Aligner TextGrids: give --data.init_args.textgrid_dir; docs/tts.md) and pass --data.init_args.manifest")
    base = os.path.dirname(os.path.abspath(path))
    utts: list[Utterance] = []
    first_line: dict[str, int] = {}
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            if not line.strip():
                continue
            where = f"{path} line {n}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{where}: not valid JSON ({e.msg} at column {e.colno})") from e
            u = parse_record(rec, where, base_dir=base, textgrid_dir=textgrid_dir)
            if u.id in first_line:
                raise ValueError(f"{where}: id {u.id!r} already appears on line {first_line[u.id]}")
            first_line[u.id] = n
            utts.append(u)
    if not utts:
        raise ValueError(f"{path}: the manifest has no utterances")
    return utts


# ==================================================================== frames
def align_to_frames(phones: Sequence[tuple[str, float, float]], num_frames: int, frontend: MelFrontend,
                    name: str | None = None) -> np.ndarray:
    """Frames per phone, int64 ``(P,)``, ``>= 0``, summing to ``num_frames`` (module docstring).

    ``ValueError`` (naming ``name``) when the alignment ends more than ``MAX_OVERRUN_S`` seconds after the
    ``num_frames`` frames, i.e. the audio is shorter than its alignment.
    """
    label = name or "alignment"
    if not len(phones):
        raise ValueError(f"{label}: no phones to align")
    if num_frames < 1:
        raise ValueError(f"{label}: num_frames must be >= 1, got {num_frames}")
    end = float(phones[-1][2])
    covered = num_frames / frontend.frames_per_second
    if end - covered > MAX_OVERRUN_S:
        raise ValueError(f"{label}: the alignment ends at {end:.3f} s but the audio gives {num_frames} frames "
                         f"({covered:.3f} s); more than {MAX_OVERRUN_S} s short, wrong audio for the alignment?")
    b = np.empty(len(phones) + 1, dtype=np.int64)
    b[0], b[-1] = 0, num_frames
    b[1:-1] = [frontend.time_to_frame(p[1]) for p in phones[1:]]
    b = np.maximum.accumulate(np.clip(b, 0, num_frames))
    return np.diff(b)


# ==================================================================== vocabulary
class PhoneVocab:
    """Phone symbols to ids: ``PAD = 0``, ``UNK = 1``, the symbols from 2 in the given order.

    :meth:`build` sorts the symbols of training utterances. :meth:`to_list` is ``["<pad>", "<unk>", *symbols]``,
    so list index == id and ``len(to_list()) == len(vocab)`` (the embedding size a net needs); checkpoints store
    it. :meth:`from_list` takes that list, or the symbols alone. :meth:`encode` maps unknown symbols to UNK and
    counts them in ``unknown``.
    """

    PAD = 0
    UNK = 1
    SPECIALS = ("<pad>", "<unk>")

    def __init__(self, symbols: Iterable[str]) -> None:
        self.symbols: list[str] = list(symbols)
        self._index: dict[str, int] = {}
        for i, s in enumerate(self.symbols):
            if not isinstance(s, str) or not s:
                raise ValueError(f"phone symbol {i} is {s!r}; expected a non-empty string")
            if s in self.SPECIALS:
                raise ValueError(f"phone symbol {s!r} is reserved for PAD / UNK")
            if s in self._index:
                raise ValueError(f"phone symbol {s!r} appears twice in the vocabulary")
            self._index[s] = i + 2
        self.unknown: Counter[str] = Counter()

    @classmethod
    def build(cls, sequences: Iterable[Iterable[str]]) -> PhoneVocab:
        """The sorted set of the symbols in ``sequences`` (e.g. the training utterances' phones)."""
        return cls(sorted({s for seq in sequences for s in seq}))

    @classmethod
    def from_list(cls, symbols: Sequence[str]) -> PhoneVocab:
        """The inverse of :meth:`to_list`; a list without the leading ``"<pad>", "<unk>"`` is the symbols alone."""
        symbols = list(symbols)
        if symbols[:2] == list(cls.SPECIALS):
            symbols = symbols[2:]
        return cls(symbols)

    def to_list(self) -> list[str]:
        """Every id's symbol: ``["<pad>", "<unk>", *symbols]``."""
        return [*self.SPECIALS, *self.symbols]

    def encode(self, symbols: Iterable[str], strict: bool = False) -> list[int]:
        """Ids of ``symbols``; an unknown one is UNK (counted in ``unknown``), or with ``strict`` a KeyError."""
        out = []
        for s in symbols:
            i = self._index.get(s)
            if i is None:
                if strict:
                    raise KeyError(f"phone {s!r} is not in the vocabulary ({len(self.symbols)} symbols)")
                self.unknown[s] += 1
                i = self.UNK
            out.append(i)
        return out

    def decode(self, ids: Iterable[int]) -> list[str]:
        """Symbols of ``ids`` (``"<pad>"`` / ``"<unk>"`` for 0 / 1)."""
        out = []
        for i in ids:
            i = int(i)
            if not 0 <= i < len(self):
                raise IndexError(f"phone id {i} is out of range for a vocabulary of {len(self)}")
            out.append(self.SPECIALS[i] if i < 2 else self.symbols[i - 2])
        return out

    def __len__(self) -> int:
        return len(self.symbols) + 2

    def __contains__(self, symbol: object) -> bool:
        return symbol in self._index

    def __eq__(self, other: object) -> bool:
        return isinstance(other, PhoneVocab) and self.symbols == other.symbols

    def __repr__(self) -> str:
        return f"PhoneVocab({len(self.symbols)} symbols + PAD, UNK)"


# ==================================================================== items, crops, batches
def crop_item(item: dict[str, Any], start: int, length: int) -> dict[str, Any]:
    """Frames ``[start, start + length)`` of an item, with the phones that overlap them (zero-length phones on
    or inside the window's edges too) and their durations clipped to the window."""
    T = item["x"].shape[0]
    if not (0 <= start and length >= 1 and start + length <= T):
        raise ValueError(f"crop [{start}, {start + length}) is outside the item's {T} frames")
    end = start + length
    d = item["durations"]
    c = torch.cat([d.new_zeros(1), d.cumsum(0)])
    lo, hi = c[:-1], c[1:]
    keep = ((lo < end) & (hi > start)) | ((d == 0) & (lo >= start) & (lo <= end))
    clipped = (torch.minimum(hi, torch.tensor(end)) - torch.maximum(lo, torch.tensor(start))).clamp(min=0)
    out = dict(item)
    out["x"] = item["x"][start:end]
    out["phone_ids"] = item["phone_ids"][keep]
    out["durations"] = clipped[keep]
    return out


def collate_mel(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pad items (``x`` (T, M), ``phone_ids`` / ``durations`` (P,), ``id`` / ``text`` / ``speaker``) into a
    batch (module docstring)."""
    if not items:
        raise ValueError("collate_mel needs at least one item")
    B = len(items)
    T = max(it["x"].shape[0] for it in items)
    P = max(it["phone_ids"].shape[0] for it in items)
    M = items[0]["x"].shape[1]
    x = torch.zeros(B, T, M, dtype=torch.float32)
    frame_mask = torch.zeros(B, T, dtype=torch.bool)
    phones = torch.zeros(B, T, dtype=torch.long)
    phone_ids = torch.zeros(B, P, dtype=torch.long)
    durations = torch.zeros(B, P, dtype=torch.long)
    phone_mask = torch.zeros(B, P, dtype=torch.bool)
    lengths = torch.zeros(B, dtype=torch.long)
    for b, it in enumerate(items):
        t, p = it["x"].shape[0], it["phone_ids"].shape[0]
        d = it["durations"].long()
        if int(d.sum()) != t:
            raise ValueError(f"item {it.get('id', b)!r}: durations sum to {int(d.sum())} but it has {t} frames")
        x[b, :t] = it["x"]
        frame_mask[b, :t] = True
        phones[b, :t] = torch.repeat_interleave(it["phone_ids"].long(), d)
        phone_ids[b, :p], durations[b, :p], phone_mask[b, :p] = it["phone_ids"], d, True
        lengths[b] = t
    return {"x": x, "frame_mask": frame_mask, "phones": phones, "phone_ids": phone_ids, "durations": durations,
            "phone_mask": phone_mask, "lengths": lengths, "id": [it["id"] for it in items],
            "text": [it["text"] for it in items], "speaker": [it["speaker"] for it in items]}


class MelFeatures:
    """What turns an utterance into an item: front-end, vocabulary, statistics and the mel cache.

    Shared by the data module and its datasets (and copied into DataLoader workers), so a vocabulary or
    statistics restored from a checkpoint reach the loaders made afterwards.
    """

    def __init__(self, frontend: MelFrontend, cache: bool) -> None:
        self.frontend = frontend
        self.vocab: PhoneVocab | None = None
        self.mean: Tensor | None = None
        self.std: Tensor | None = None
        self.cache: dict[str, Tensor] | None = {} if cache else None

    def log_mel(self, utt: Utterance, wav: Tensor | None = None, cache: bool = True) -> Tensor:
        """Raw log-mel ``(T, M)`` of the utterance, from ``wav`` when given, else its audio file; kept in the
        cache (by id) when the cache is on and ``cache``."""
        use = cache and self.cache is not None
        if use and utt.id in self.cache:
            return self.cache[utt.id]
        if wav is None:
            wav = load_audio(utt.audio, self.frontend.sample_rate)
        mel = self.frontend.mel(wav)
        if use:
            self.cache[utt.id] = mel
        return mel

    def normalize(self, mel: Tensor) -> Tensor:
        if self.mean is None or self.std is None:
            raise RuntimeError("the mel statistics are not known yet: call setup() (or load_state_dict()) first")
        return (mel - self.mean.to(mel)) / self.std.to(mel)

    def denormalize(self, x: Tensor) -> Tensor:
        if self.mean is None or self.std is None:
            raise RuntimeError("the mel statistics are not known yet: call setup() (or load_state_dict()) first")
        return x * self.std.to(x) + self.mean.to(x)

    def item(self, utt: Utterance, wav: Tensor | None = None, cache: bool = True) -> dict[str, Any]:
        """The whole utterance: ``x`` (T, M) normalized, ``phone_ids`` / ``durations`` (P,), names."""
        if self.vocab is None:
            raise RuntimeError("the phone vocabulary is not known yet: call setup() (or load_state_dict()) first")
        mel = self.log_mel(utt, wav, cache)
        dur = align_to_frames(utt.phones, mel.shape[0], self.frontend, name=f"utterance {utt.id!r} ({utt.audio})")
        return {"x": self.normalize(mel), "phone_ids": torch.tensor(self.vocab.encode(utt.symbols), dtype=torch.long),
                "durations": torch.from_numpy(dur), "id": utt.id, "text": utt.text, "speaker": utt.speaker}


def _crop(item: dict[str, Any], max_frames: int, mode: str | None,
          generator: torch.Generator | None = None, min_frames: int | None = None) -> dict[str, Any]:
    """The item's window: ``"first"`` its first ``max_frames``; ``"random"`` a uniformly placed window of
    ``max_frames``, or, with ``min_frames``, of a length drawn uniformly from ``[min_frames, max_frames]`` first
    (an item no longer than the drawn length is kept whole); None the whole item."""
    T = item["x"].shape[0]
    length = max_frames
    if mode == "random" and min_frames is not None and min_frames < max_frames:
        length = int(torch.randint(min_frames, max_frames + 1, (), generator=generator))
    if mode is None or T <= length:
        return item
    start = int(torch.randint(0, T - length + 1, (), generator=generator)) if mode == "random" else 0
    return crop_item(item, start, length)


def _check_min_frames(min_frames: Any, max_frames: int) -> int | None:
    """``min_frames`` as None or an int in ``[1, max_frames]``, else a ``ValueError`` naming the option."""
    if min_frames is None:
        return None
    if (isinstance(min_frames, bool) or not isinstance(min_frames, (int, float)) or int(min_frames) != min_frames
            or not 1 <= min_frames <= max_frames):
        raise ValueError(f"min_frames must be null or an integer in [1, max_frames={max_frames}] (the shortest "
                         f"random training crop; each crop's length is drawn from [min_frames, max_frames]), got "
                         f"{min_frames!r}")
    return int(min_frames)


def _check_join(join: Any) -> int:
    """``join`` as an int >= 1, else a ``ValueError`` naming the option."""
    if isinstance(join, bool) or not isinstance(join, (int, float)) or int(join) != join or join < 1:
        raise ValueError(f"join must be an integer >= 1 (training utterances of one speaker joined into one item "
                         f"before cropping), got {join!r}")
    return int(join)


def join_items(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Items one after the other, as one utterance: frames, phones and durations concatenated (so the durations
    still sum to the frames), texts joined by a space, ids by ``+``; the speaker is the first item's."""
    if not items:
        raise ValueError("join_items needs at least one item")
    if len(items) == 1:
        return items[0]
    first = items[0]
    return {**first, "x": torch.cat([it["x"] for it in items]),
            "phone_ids": torch.cat([it["phone_ids"] for it in items]),
            "durations": torch.cat([it["durations"] for it in items]),
            "id": "+".join(str(it["id"]) for it in items), "text": " ".join(it["text"] for it in items)}


class MelDataset(SeededAugmentation, Dataset):
    """Items of ``utterances`` (``crop``: ``"random"`` / ``"first"`` window of ``max_frames``, or None;
    ``min_frames``: a random window's length is drawn from ``[min_frames, max_frames]`` per item).

    ``join > 1`` (training): item ``i`` is utterance ``i`` followed by further utterances of the same speaker,
    drawn at random without replacement, until it has at least ``max_frames`` frames or ``join`` utterances
    (:func:`join_items`), then cropped: training sequences as long as the multi-sentence utterances a model is
    asked to speak, and a masked span that may continue across a sentence boundary, as a continuation prompt does.
    Nearly every joined item is then exactly ``max_frames`` long, so utterances much shorter than that are rarer
    in training than without joining, unless ``min_frames`` spreads the crop lengths out.

    A random crop (and join) of item ``i`` is a function of the seed, the epoch and ``i``
    (:class:`datamodules.loaders.SeededAugmentation`), so a resumed run crops the same windows.
    """

    def __init__(self, features: MelFeatures, utterances: list[Utterance], max_frames: int,
                 crop: str | None = None, join: int = 1, min_frames: int | None = None) -> None:
        if crop not in (None, "random", "first"):
            raise ValueError(f"crop must be 'random', 'first' or None, got {crop!r}")
        self.features, self.utterances, self.max_frames, self.crop = features, utterances, max_frames, crop
        self.join = _check_join(join)
        self.min_frames = _check_min_frames(min_frames, max_frames)
        self._by_speaker: dict[str, list[int]] = {}
        for k, u in enumerate(utterances):
            self._by_speaker.setdefault(u.speaker, []).append(k)

    def __len__(self) -> int:
        return len(self.utterances)

    def __getitem__(self, i: int) -> dict[str, Any]:
        g = self.aug_generator(i)
        item = self.features.item(self.utterances[i])
        if self.join > 1:
            others = [k for k in self._by_speaker[self.utterances[i].speaker] if k != i]
            order = torch.randperm(len(others), generator=g).tolist()  # without replacement
            parts, frames = [item], item["x"].shape[0]
            for k in order:
                if frames >= self.max_frames or len(parts) >= self.join:
                    break
                parts.append(self.features.item(self.utterances[others[k]]))
                frames += parts[-1]["x"].shape[0]
            item = join_items(parts)
        return _crop(item, self.max_frames, self.crop, g, self.min_frames)


# ==================================================================== shards
def decode_shard_sample(sample: dict[str, Any], sample_rate: int,
                        textgrid_dir: str | None = None) -> tuple[Utterance, Tensor]:
    """A webdataset sample (``flac`` or ``wav`` bytes + ``json``) as ``(Utterance, wav (N,))``."""
    key, url = sample.get("__key__", "?"), sample.get("__url__", "?")
    where = f"{url} sample {key!r}"
    ext = next((k for k in AUDIO_KEYS if k in sample), None)
    if ext is None or "json" not in sample:
        got = sorted(k for k in sample if not k.startswith("__"))
        raise ValueError(f"{where}: a sample needs 'flac' or 'wav' and 'json', got {got}")
    rec = sample["json"]
    if isinstance(rec, (bytes, bytearray, str)):
        try:
            rec = json.loads(rec)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{where}: the json is not valid JSON ({e})") from e
    utt = parse_record(rec, where, textgrid_dir=textgrid_dir, audio=f"{url}#{key}.{ext}")
    return utt, load_audio(sample[ext], sample_rate, name=f"{where} ({ext})")


class _ShardItems:
    """Picklable pipeline stage: decoded samples -> cropped items, heldout speakers dropped."""

    def __init__(self, features: MelFeatures, textgrid_dir: str | None, skip_speakers: set[str],
                 max_frames: int, crop: str | None, min_frames: int | None = None) -> None:
        self.features, self.textgrid_dir, self.skip = features, textgrid_dir, skip_speakers
        self.max_frames, self.crop, self.min_frames = max_frames, crop, min_frames

    def __call__(self, src: Iterable[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        for sample in src:
            utt, wav = decode_shard_sample(sample, self.features.frontend.sample_rate, self.textgrid_dir)
            if utt.speaker in self.skip:
                continue
            # a stream is not cached: every epoch reads the shards again
            yield _crop(self.features.item(utt, wav, cache=False), self.max_frames, self.crop, None, self.min_frames)


def count_shard_samples(shards: str, skip_speakers: Iterable[str] = ()) -> int | None:
    """Samples (keys with a ``.json`` member) in local tar shards, from the tar headers only; None when a
    shard is not a local file (a ``pipe:`` or URL). With ``skip_speakers`` the json records are read and
    those speakers' samples are not counted (the training samples when speakers are held out)."""
    skip = {str(s) for s in skip_speakers}
    if not skip:
        return _count_shards(shards, member="json")
    return _count_shards(shards, member="json", accept=_SpeakerNotIn(skip))


class _SpeakerNotIn:
    """``accept`` for :func:`count_shard_samples`: the json record's speaker is not one of ``speakers``
    (an unreadable record counts: decoding it reports the error with its key)."""

    def __init__(self, speakers: set[str]) -> None:
        self.speakers = speakers

    def __call__(self, raw: bytes) -> bool:
        try:
            return str(json.loads(raw).get("speaker")) not in self.speakers
        except (ValueError, AttributeError):
            return True


# ==================================================================== data module
class MelDataModule(LightningDataModule):
    """Log-mel + phone alignment batches for TTS from a manifest or webdataset shards (module docstring).

    After :meth:`setup`: ``frontend`` (:class:`MelFrontend`), ``vocab`` (:class:`PhoneVocab`), ``mel_mean`` /
    ``mel_std`` (float32 ``(n_mels,)``), :meth:`utterances` per split, :meth:`load_item` for a whole
    utterance, and :meth:`metadata`, which is also the ``state_dict`` Lightning stores in checkpoints.
    ``shuffle_buffer`` (an addition to the shared spec) is the webdataset sample shuffle buffer of the train shards;
    ``epoch_samples`` the training samples per epoch over all ranks with shards (default: counted, heldout speakers
    not counted), so that every rank steps ``epoch_samples // (world_size x batch_size)`` batches. ``join`` (> 1, a
    manifest only) joins training utterances of one speaker into items of up to ``max_frames`` frames
    (:class:`MelDataset`); validation and test utterances are never joined. ``min_frames`` (default: None, every
    random training crop is ``max_frames`` long) draws each training crop's length uniformly from
    ``[min_frames, max_frames]``, so training also sees sequences as short as the shorter test utterances.
    """

    def __init__(
        self,
        manifest: str | None = None,
        shards: str | None = None,
        val_shards: str | None = None,
        textgrid_dir: str | None = None,
        frontend: dict | None = None,
        batch_size: int = 16,
        max_frames: int = 400,
        val_fraction: float = 0.05,
        heldout_speakers: list[str] | None = None,
        num_workers: int = 0,
        seed: int = 0,
        stats_utterances: int = 2000,
        cache_mels: bool = True,
        shuffle_buffer: int = 1000,
        epoch_samples: int | None = None,
        join: int = 1,
        min_frames: int | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if (manifest is None) == (shards is None):
            raise ValueError("MelDataModule needs exactly one of the options manifest and shards")
        if val_shards is not None and shards is None:
            raise ValueError("the option val_shards goes with shards; a manifest has its own splits")
        for k, v, lo in (("batch_size", batch_size, 1), ("max_frames", max_frames, 1), ("num_workers", num_workers, 0),
                         ("stats_utterances", stats_utterances, 1), ("shuffle_buffer", shuffle_buffer, 0)):
            if int(v) != v or v < lo:
                raise ValueError(f"{k} must be an integer >= {lo}, got {v}")
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        if isinstance(heldout_speakers, str):
            raise ValueError(f"heldout_speakers must be a list of speaker names, got the string {heldout_speakers!r}")
        self.manifest = None if manifest is None else os.path.abspath(os.path.expanduser(manifest))
        self.shards, self.val_shards, self.textgrid_dir = shards, val_shards, textgrid_dir
        self._frontend_given = frontend is not None
        self.features = MelFeatures(MelFrontend.from_dict(frontend), cache=bool(cache_mels))
        self.batch_size, self.max_frames, self.val_fraction = int(batch_size), int(max_frames), float(val_fraction)
        self.heldout_speakers = [str(s) for s in (heldout_speakers or [])]
        self.num_workers, self.seed, self.stats_utterances = int(num_workers), int(seed), int(stats_utterances)
        self.shuffle_buffer = int(shuffle_buffer)
        if epoch_samples is not None and (isinstance(epoch_samples, bool) or int(epoch_samples) != epoch_samples
                                          or epoch_samples < 1):
            raise ValueError(f"epoch_samples must be a positive integer or null, got {epoch_samples!r}")
        self.epoch_samples = None if epoch_samples is None else int(epoch_samples)
        self.join = _check_join(join)
        self.min_frames = _check_min_frames(min_frames, self.max_frames)
        if self.join > 1 and shards is not None:
            raise ValueError("the option join needs a manifest (it draws further utterances of a speaker); with "
                             "shards give join: 1")
        self._splits: dict[str, list[Utterance]] | None = None
        self._meta: dict[str, Any] | None = None
        self._restored: dict[str, Any] | None = None
        self._ready = False

    # ---------------------------------------------------------------- attributes
    @property
    def frontend(self) -> MelFrontend:
        return self.features.frontend

    @property
    def vocab(self) -> PhoneVocab | None:
        return self.features.vocab

    @property
    def mel_mean(self) -> Tensor | None:
        return self.features.mean

    @property
    def mel_std(self) -> Tensor | None:
        return self.features.std

    def normalize(self, mel: Tensor) -> Tensor:
        """``(mel - mean) / std`` per mel bin (last dimension)."""
        return self.features.normalize(mel)

    def denormalize(self, x: Tensor) -> Tensor:
        """``x * std + mean``: the inverse of :meth:`normalize`."""
        return self.features.denormalize(x)

    # ---------------------------------------------------------------- splits
    def split(self, utts: list[Utterance]) -> dict[str, list[Utterance]]:
        """``{"train", "val", "test"}`` utterance lists, each in manifest order (module docstring)."""
        heldout = set(self.heldout_speakers)
        missing = sorted(heldout - {u.speaker for u in utts})
        if missing:
            warnings.warn(f"{self.manifest}: heldout speaker(s) {', '.join(map(repr, missing))} are not in the "
                          "manifest", stacklevel=3)
        with_split = [u for u in utts if u.split is not None]
        if with_split:
            if len(with_split) != len(utts):
                u = next(u for u in utts if u.split is None)
                raise ValueError(f"{self.manifest}: utterance {u.id!r} has no 'split' but {len(with_split)} others "
                                 "have one; give every line a split, or none (then val_fraction splits)")
            out = {s: [u for u in utts if u.split == s and u.speaker not in heldout] for s in SPLITS}
            out["test"] = [u for u in utts if u.split == "test" or u.speaker in heldout]
            return out
        rest = [u for u in utts if u.speaker not in heldout]
        n = len(rest)
        n_val = min(max(1, round(self.val_fraction * n)), n - 1) if self.val_fraction > 0 and n >= 2 else 0
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(self.seed)).tolist()
        val = set(perm[:n_val])
        return {"train": [u for i, u in enumerate(rest) if i not in val],
                "val": [u for i, u in enumerate(rest) if i in val],
                "test": [u for u in utts if u.speaker in heldout]}

    def utterances(self, split: str) -> list[Utterance]:
        """The utterances of ``split`` (train / val / test) of the manifest."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
        if self._splits is None:
            if self.shards is not None:
                raise ValueError("utterances() lists a manifest's splits; this data module reads shards "
                                 "(iterate val_dataloader() instead)")
            raise RuntimeError("MelDataModule.utterances() needs setup() first")
        return list(self._splits[split])

    def load_item(self, utt: Utterance) -> dict[str, Any]:
        """A whole utterance as an item (``x`` normalized (T, M), ``phone_ids``, ``durations``, names), e.g. a
        test prompt; batch items with :func:`collate_mel`."""
        return self.features.item(utt)

    # ---------------------------------------------------------------- setup
    def setup(self, stage: str | None = None) -> None:
        if self._ready:
            return
        if self.manifest is not None:
            self._setup_manifest()
        else:
            self._setup_shards()
        self._ready = True
        if self._restored is not None:
            self._reconcile(self._restored)

    def _setup_manifest(self) -> None:
        utts = read_manifest(self.manifest, self.textgrid_dir)
        splits = self.split(utts)
        train = splits["train"]
        if not train:
            raise ValueError(f"{self.manifest}: no training utterances (after holding out "
                             f"{self.heldout_speakers or 'no speakers'} and the validation split)")
        f = self.features
        data_vocab = PhoneVocab.build(u.symbols for u in train)
        if f.cache is not None:  # every mel now, so a bad file or alignment fails setup, not an epoch
            for u in train + splits["val"]:
                _check_alignment(f, u, f.log_mel(u))
        if len(train) > self.stats_utterances:
            pick = torch.randperm(len(train), generator=torch.Generator().manual_seed(self.seed + 1))
            stats_utts = [train[i] for i in sorted(pick[: self.stats_utterances].tolist())]
        else:
            stats_utts = train
        mean, std, frames = _mel_stats(_check_alignment(f, u, f.log_mel(u)) for u in stats_utts)
        self._splits = splits
        self._set_data(data_vocab, mean, std)
        self._meta = {
            "manifest": self.manifest, "shards": None, "val_shards": None,
            "num_train": len(train), "num_val": len(splits["val"]), "num_test": len(splits["test"]),
            "speakers_train": sorted({u.speaker for u in train}),
            "speakers_test": sorted({u.speaker for u in splits["test"]}),
            "stats_utterances": len(stats_utts), "stats_frames": frames,
        }

    def _setup_shards(self) -> None:
        f = self.features
        heldout = set(self.heldout_speakers)
        ds = (sample for url in shard_urls(self.shards) for sample in read_shard(url))  # a bad shard: ShardError
        utts: list[Utterance] = []
        mels: list[Tensor] = []
        for sample in ds:
            utt, wav = decode_shard_sample(sample, f.frontend.sample_rate, self.textgrid_dir)
            if utt.speaker in heldout:
                continue
            mel = _check_alignment(f, utt, f.frontend.mel(wav))
            utts.append(utt)
            mels.append(mel)
            if len(utts) >= self.stats_utterances:
                break
        if not utts:
            raise ValueError(f"{self.shards}: no training samples (heldout speakers {sorted(heldout)} removed)")
        mean, std, frames = _mel_stats(mels)
        self._splits = None
        self._set_data(PhoneVocab.build(u.symbols for u in utts), mean, std)
        num = count_shard_samples(self.shards)
        self._meta = {
            "manifest": None, "shards": self.shards, "val_shards": self.val_shards,
            "num_train": num, "num_val": None if self.val_shards is None else count_shard_samples(self.val_shards),
            "num_test": None,
            "speakers_train": sorted({u.speaker for u in utts}), "speakers_test": sorted(heldout),
            "stats_utterances": len(utts), "stats_frames": frames,
        }

    def _set_data(self, vocab: PhoneVocab, mean: Tensor, std: Tensor) -> None:
        self.features.vocab, self.features.mean, self.features.std = vocab, mean, std

    # ---------------------------------------------------------------- metadata
    def metadata(self) -> dict[str, Any]:
        """Plain-Python description of the data (JSON-serializable): what a checkpoint needs to synthesize."""
        if self._meta is None or self.vocab is None or self.mel_mean is None:
            raise RuntimeError("MelDataModule.metadata() needs setup() (or load_state_dict()) first")
        out = {"frontend": self.frontend.to_dict(), "vocab": self.vocab.to_list(),
               "mel_mean": self.mel_mean.tolist(), "mel_std": self.mel_std.tolist(), **self._meta,
               "heldout_speakers": list(self.heldout_speakers), "max_frames": self.max_frames,
               "textgrid_dir": None if self.textgrid_dir is None else os.path.abspath(self.textgrid_dir)}
        return json.loads(json.dumps(out))

    def state_dict(self) -> dict[str, Any]:
        return self.metadata() if self._meta is not None else {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore :meth:`metadata` (e.g. from a checkpoint).

        Before :meth:`setup` it sets the front-end (when the option ``frontend`` was not given; else they must
        match), vocabulary and statistics, so a model can be rebuilt without the data; :meth:`setup` then
        reconciles them with the data. After setup a different front-end is an error (the mels are made with
        this one), and a different vocabulary or statistics a warning: the checkpoint's are used, since the model
        was trained with them (the data's unseen phones map to UNK).
        """
        if not state_dict:
            return
        meta = json.loads(json.dumps(dict(state_dict)))
        for k in ("frontend", "vocab", "mel_mean", "mel_std"):
            if k not in meta:
                raise KeyError(f"MelDataModule.load_state_dict: the state has no {k!r} (keys: {sorted(meta)})")
        ck = MelFrontend.from_dict(meta["frontend"])
        if self._ready:
            self._reconcile(meta)
            return
        if ck != self.frontend:
            if self._frontend_given:
                ck.check_compatible(self.frontend, what="data module option frontend")
            self.features.frontend = ck
        self._set_data(PhoneVocab.from_list(meta["vocab"]), torch.tensor(meta["mel_mean"], dtype=torch.float32),
                       torch.tensor(meta["mel_std"], dtype=torch.float32))
        self._meta = {k: v for k, v in meta.items() if k not in ("frontend", "vocab", "mel_mean", "mel_std",
                                                                 "heldout_speakers", "max_frames", "textgrid_dir")}
        self._restored = meta

    def _reconcile(self, meta: dict[str, Any]) -> None:
        MelFrontend.from_dict(meta["frontend"]).check_compatible(self.frontend, what="data")
        src = self.manifest or self.shards
        vocab = PhoneVocab.from_list(meta["vocab"])
        if vocab != self.vocab:
            new = sorted(set(self.vocab.symbols) - set(vocab.symbols))
            warnings.warn(f"the checkpoint's phone vocabulary ({len(vocab)} ids) differs from the one built from "
                          f"{src} ({len(self.vocab)}); using the checkpoint's"
                          + (f" (phones {new} map to UNK)" if new else ""), stacklevel=3)
        mean = torch.tensor(meta["mel_mean"], dtype=torch.float32)
        std = torch.tensor(meta["mel_std"], dtype=torch.float32)
        if mean.shape != self.mel_mean.shape or not (torch.allclose(mean, self.mel_mean, rtol=1e-4, atol=1e-4)
                                                     and torch.allclose(std, self.mel_std, rtol=1e-4, atol=1e-4)):
            warnings.warn(f"the checkpoint's mel statistics differ from the ones of {src}; using the checkpoint's",
                          stacklevel=3)
        self._set_data(vocab, mean, std)
        self._restored = None

    # ---------------------------------------------------------------- loaders
    def _shard_loader(self, urls: str, train: bool) -> ShardLoader:
        """Rank- and worker-split shards (:func:`datamodules.shards.shard_loader`): training has a fixed epoch of
        ``epoch_samples`` samples over all ranks (default: the train shards' samples without heldout speakers)."""
        skip = set(self.heldout_speakers) if train else set()
        stage = _ShardItems(self.features, self.textgrid_dir, skip, self.max_frames, "random" if train else "first",
                            self.min_frames if train else None)
        return shard_loader(urls, stage, train=train, batch_size=self.batch_size, num_workers=self.num_workers,
                            seed=self.seed, shuffle_buffer=self.shuffle_buffer,
                            epoch_samples=self.epoch_samples if train else None,
                            count=lambda u: count_shard_samples(u, skip), trainer=self.trainer,
                            collate_fn=collate_mel)

    def _check_ready(self) -> None:
        if not self._ready:
            raise RuntimeError("MelDataModule: call setup() before asking for a dataloader")

    def train_dataloader(self) -> DataLoader:
        self._check_ready()
        if self.shards is not None:
            return self._shard_loader(self.shards, train=True)
        train = self._splits["train"]
        if len(train) < self.batch_size:
            raise ValueError(f"{self.manifest}: {len(train)} training utterances, fewer than batch_size="
                             f"{self.batch_size} (drop_last=True would give no batch); lower the option batch_size")
        # shuffled by seed and resumable mid-epoch (datamodules.loaders.train_loader)
        return train_loader(MelDataset(self.features, train, self.max_frames, crop="random", join=self.join,
                                       min_frames=self.min_frames),
                            batch_size=self.batch_size, seed=self.seed, num_workers=self.num_workers,
                            collate_fn=collate_mel)

    def val_dataloader(self) -> DataLoader | list:
        self._check_ready()
        if self.shards is not None:
            if self.val_shards is None:
                return []
            return self._shard_loader(self.val_shards, train=False)
        val = self._splits["val"]
        if not val:
            return []
        return DataLoader(MelDataset(self.features, val, self.max_frames, crop="first"), batch_size=self.batch_size,
                          num_workers=self.num_workers, collate_fn=collate_mel)


def _check_alignment(features: MelFeatures, utt: Utterance, mel: Tensor) -> Tensor:
    """``mel``, after :func:`align_to_frames` accepted the utterance's phones for its frames."""
    align_to_frames(utt.phones, mel.shape[0], features.frontend, name=f"utterance {utt.id!r} ({utt.audio})")
    return mel


def _mel_stats(mels: Iterable[Tensor]) -> tuple[Tensor, Tensor, int]:
    """Per-bin mean and population std (floored at ``STD_FLOOR``) over all frames, float64 sums; and the frame
    count."""
    s = sq = None
    n = 0
    for m in mels:
        m = m.double()
        if s is None:
            s, sq = m.sum(0), (m * m).sum(0)
        else:
            s, sq = s + m.sum(0), sq + (m * m).sum(0)
        n += m.shape[0]
    if s is None or n == 0:
        raise ValueError("no frames to compute the mel statistics from")
    mean = s / n
    std = (sq / n - mean * mean).clamp(min=0).sqrt().clamp(min=STD_FLOOR)
    return mean.float(), std.float(), n
