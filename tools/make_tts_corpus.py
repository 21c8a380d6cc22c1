#!/usr/bin/env python
"""Make a multi-speaker English TTS corpus with eSpeak NG: wavs, a JSON-lines manifest with exact alignments, shards.

No speech corpus can be downloaded on these machines, so ``gf``'s CPU-scale speech results use this one::

    python tools/make_tts_corpus.py --out data/tts/espeak [--utterances 4000] [--seed 0] [--texts FILE]

* **Speakers** are eSpeak voice variants x base pitch x rate. The training speakers use ``--train-variants``; the
  test speakers use ``--test-variants``, variants never heard in training (zero-shot). The defaults are variants that
  Whisper tiny.en recognises best on clean eSpeak speech at pitch 50 and 175 words per minute (measured here on six
  short proverbs: 0.34-0.53 word error for these; ``Lee``, ``boris``, ``linda``, ``norbert``, ``belinda``, ``ed``
  and ``iven`` were 0.7-0.96 and are left out).
* **Sentences** come from ``--texts`` (one sentence a line), else from Debian's ``fortunes`` files when present
  (``apt-get install fortunes-min fortunes``), else from ``tasks/tts/sentences.txt`` shipped in the repo. They are
  filtered (5-16 words, letters and simple punctuation only: no digits, no all-caps words and no capitalised
  words but the first and "I" (numbers, acronyms and names are read or spelled in ways a transcript does not show)), de-duplicated and shuffled by the seed. The test and validation
  sentences are never spoken in training; test sentences are the longer ones (>= 9 words), and a test utterance
  speaks ``--test-join`` (default 2) of them in a row, about 6 s (Voicebox evaluates on 4-10 s utterances), so
  that a 3 s prompt leaves words to continue.
* **Alignments** are exact: eSpeak's phoneme and word events (:mod:`tasks.tts.espeak`), in seconds.
* **Output** in ``--out``: ``wavs/{split}/{id}.wav`` (16-bit, ``--sample-rate``, default 16 kHz), ``manifest.jsonl``
  (``id, audio, text, speaker, split, phones, words, duration, voice, pitch, rate``), webdataset shards
  ``shards/{split}-{k:06d}.tar`` with ``{id}.flac`` + ``{id}.json``, and ``corpus.json`` (the arguments and speakers).
  Splits: ``train`` (training speakers), ``val`` (training speakers, held-out sentences), ``test`` (held-out speakers
  and sentences). The same command line gives the same corpus: eSpeak keeps a pitch-flutter state from one
  synthesis to the next that its API cannot reset, so the guarantee is per fresh process (a second ``main()`` in
  the same process differs slightly). Files are written to temporary names and renamed.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

FORTUNES_DIR = Path("/usr/share/games/fortunes")
SHIPPED_SENTENCES = ROOT / "tasks" / "tts" / "sentences.txt"
TRAIN_VARIANTS = ["m1", "m2", "david", "benjamin", "adam", "m7", "edward", "m6", "m5", "Storm", "f4", "klatt"]
TEST_VARIANTS = ["m3", "Reed", "f5"]
PITCHES = [35, 50, 65]
RATES = [150, 175, 200]
_PRONOUN_I = {"I", "I'm", "I'll", "I've", "I'd"}
_ALLOWED = re.compile(r"^[A-Z][A-Za-z ,.'!?;:-]*[A-Za-z][.!?]$")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--utterances", type=int, default=4000, help="training utterances (default 4000, ~4 h)")
    p.add_argument("--val-utterances", type=int, default=100)
    p.add_argument("--test-utterances", type=int, default=120, help="held-out-speaker utterances (default 120)")
    p.add_argument("--test-join", type=int, default=2,
                   help="held-out sentences per test utterance (default 2: ~6 s, so a 3 s prompt leaves words)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--texts", default=None, help="a text file, one sentence a line (default: fortunes, else shipped)")
    p.add_argument("--train-variants", default=",".join(TRAIN_VARIANTS), help="comma-separated eSpeak variants")
    p.add_argument("--test-variants", default=",".join(TEST_VARIANTS), help="held-out variants (zero-shot)")
    p.add_argument("--pitches", default=",".join(map(str, PITCHES)))
    p.add_argument("--rates", default=",".join(map(str, RATES)), help="speaking rates, words per minute")
    p.add_argument("--sample-rate", type=int, default=16000)
    p.add_argument("--shard-size", type=int, default=500, help="utterances per shard")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


# ---------------------------------------------------------------------------------------------------- sentences
def clean_sentence(s: str) -> str | None:
    """``s`` with normalised spaces when it is a usable sentence (5-16 words, see the module docstring), else None."""
    s = " ".join(s.replace("\u2019", "'").split())
    if not _ALLOWED.match(s):
        return None
    words = s.split()
    if not 5 <= len(words) <= 16:
        return None
    if any(len(w.strip(",.'!?;:-")) > 1 and w.strip(",.'!?;:-").isupper() for w in words):
        return None
    if "--" in s or " ." in s or " ," in s:
        return None
    if any(w[0].isupper() and w.strip(",.'!?;:-") not in _PRONOUN_I for w in words[1:]):
        return None  # names and titles: eSpeak and an ASR model spell them differently
    return s


def split_sentences(block: str) -> list[str]:
    block = " ".join(block.split())
    return [m.strip() for m in re.findall(r"[^.!?]+[.!?]", block)]


def fortune_sentences(directory: Path = FORTUNES_DIR) -> list[str]:
    """Sentences of the ``fortunes`` files (entries separated by ``%`` lines), one per usable sentence."""
    out = []
    for f in sorted(directory.iterdir()):
        if f.suffix in (".dat", ".u8") or not f.is_file() or f.name.endswith("-o"):
            continue
        try:
            text = f.read_text(encoding="utf-8", errors="strict")
        except UnicodeDecodeError:
            continue
        for entry in re.split(r"^%\s*$", text, flags=re.M):
            if "\t" in entry or re.search(r"^\s*--", entry, flags=re.M):  # quotations with attributions, verse
                entry = re.split(r"^\s*--", entry, flags=re.M)[0]
            out.extend(split_sentences(entry))
    return out


def load_sentences(texts: str | None) -> tuple[list[str], str]:
    """(usable sentences, source) from ``texts``, the fortunes, or the shipped list."""
    if texts is not None:
        path = Path(texts)
        if not path.is_file():
            raise FileNotFoundError(f"--texts {texts}: no such file")
        raw, source = path.read_text(encoding="utf-8").splitlines(), str(path)
    elif FORTUNES_DIR.is_dir() and any(FORTUNES_DIR.iterdir()):
        raw, source = fortune_sentences(), str(FORTUNES_DIR)
    else:
        raw, source = SHIPPED_SENTENCES.read_text(encoding="utf-8").splitlines(), str(SHIPPED_SENTENCES)
    seen, out = set(), []
    rejected = duplicates = 0
    for s in raw:
        if not s.strip():
            continue
        c = clean_sentence(s)
        if c is None:
            rejected += 1
        elif c.lower() in seen:
            duplicates += 1
        else:
            seen.add(c.lower())
            out.append(c)
    if texts is not None and (rejected or duplicates):
        print(f"make_tts_corpus: {texts}: kept {len(out)} sentences, left out {rejected} that the filter rejects "
              f"(5-16 words, letters and simple punctuation, no digits or names) and {duplicates} duplicates",
              file=sys.stderr)
    if not out:
        raise ValueError(f"{source}: no usable sentences (5-16 words of letters and simple punctuation, one a line)")
    return out, source


# ---------------------------------------------------------------------------------------------------- speakers
def speakers(variants: list[str], pitches: list[int], rates: list[int]):
    from tasks.tts.espeak import Speaker

    return [Speaker(v, p, r) for v in variants for p in pitches for r in rates]


def plan(args, sentences: list[str]) -> list[dict]:
    """Which sentence each utterance speaks, with which speaker, in which split (deterministic by the seed)."""
    rng = random.Random(args.seed)
    sentences = sorted(sentences)
    rng.shuffle(sentences)
    long_ones = [s for s in sentences if len(s.split()) >= 9]
    n_test_sent = min(len(long_ones) // 3, args.test_utterances)
    test_sent = long_ones[:n_test_sent]
    rest = [s for s in sentences if s not in set(test_sent)]
    n_val_sent = min(len(rest) // 10, args.val_utterances)
    val_sent, train_sent = rest[:n_val_sent], rest[n_val_sent:]
    if not train_sent or not test_sent or not val_sent:
        raise ValueError(f"only {len(sentences)} usable sentences: too few to hold out validation and test sentences")
    train_spk = speakers(args.train_variants, args.pitches, args.rates)
    test_spk = speakers(args.test_variants, args.pitches, args.rates)
    items = []
    for split, n, sents, spks in (("train", args.utterances, train_sent, train_spk),
                                  ("val", args.val_utterances, val_sent, train_spk),
                                  ("test", args.test_utterances, test_sent, test_spk)):
        join = args.test_join if split == "test" else 1
        for i in range(n):
            spk = spks[rng.randrange(len(spks))]
            text = " ".join(sents[(i + k) % len(sents)] for k in range(join))
            items.append({"split": split, "index": i, "text": text, "speaker": spk})
    return items


# ---------------------------------------------------------------------------------------------------- writing
def _resample(wav: np.ndarray, sr_in: int, sr_out: int) -> np.ndarray:
    if sr_in == sr_out:
        return wav
    import torch
    import torchaudio

    return torchaudio.functional.resample(torch.from_numpy(wav), sr_in, sr_out).numpy()


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def main(argv=None) -> dict:
    import soundfile as sf
    import torch
    from tqdm import tqdm

    from tasks.tts.espeak import engine

    args = parse_args(argv)
    torch.set_num_threads(1)
    for name in ("train_variants", "test_variants"):
        setattr(args, name, [v for v in getattr(args, name).split(",") if v])
    args.pitches = [int(v) for v in args.pitches.split(",")]
    args.rates = [int(v) for v in args.rates.split(",")]
    overlap = set(args.train_variants) & set(args.test_variants)
    if overlap:
        raise SystemExit(f"--test-variants must be unseen in training; {sorted(overlap)} are in --train-variants")
    out = Path(args.out)
    sentences, source = load_sentences(args.texts)
    items = plan(args, sentences)
    es = engine()
    records = []
    for item in tqdm(items, desc="make_tts_corpus", disable=args.no_progress, mininterval=2.0):
        spk = item["speaker"]
        syn = es.synthesize(item["text"], spk)
        wav = _resample(syn.wav / 32768.0, syn.sample_rate, args.sample_rate).astype(np.float32)
        uid = f"{item['split']}-{item['index']:06d}"
        rel = Path("wavs") / item["split"] / f"{uid}.wav"
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        sf.write(buf, wav, args.sample_rate, subtype="PCM_16", format="WAV")
        _atomic_write(out / rel, buf.getvalue())
        dur = len(wav) / args.sample_rate
        records.append({
            "id": uid, "audio": str(rel), "text": item["text"], "speaker": spk.name, "split": item["split"],
            "phones": [[p, round(s, 5), round(min(e, dur), 5)] for p, s, e in syn.phones],
            "words": [[w, round(s, 5), round(min(e, dur), 5)] for w, s, e in syn.words],
            "duration": round(dur, 5), "voice": spk.variant, "pitch": spk.pitch, "rate": spk.rate,
        })
    lines = "".join(json.dumps(r) + "\n" for r in records)
    _atomic_write(out / "manifest.jsonl", lines.encode())
    write_shards(out, records, args.shard_size, args.sample_rate)
    summary = {
        "out": str(out), "source": source, "sentences": len(sentences), "seed": args.seed,
        "utterances": {s: sum(r["split"] == s for r in records) for s in ("train", "val", "test")},
        "hours": {s: round(sum(r["duration"] for r in records if r["split"] == s) / 3600, 3) for s in ("train", "val", "test")},
        "train_variants": args.train_variants, "test_variants": args.test_variants, "pitches": args.pitches,
        "rates": args.rates, "test_join": args.test_join, "sample_rate": args.sample_rate, "espeak_sample_rate": es.sample_rate,
    }
    _atomic_write(out / "corpus.json", (json.dumps(summary, indent=2) + "\n").encode())
    print(json.dumps(summary))
    return summary


def write_shards(out: Path, records: list[dict], shard_size: int, sample_rate: int) -> None:
    """``shards/{split}-{k:06d}.tar``: ``{id}.flac`` and ``{id}.json`` (the manifest record without ``audio``)."""
    import soundfile as sf
    import webdataset as wds

    (out / "shards").mkdir(parents=True, exist_ok=True)
    for split in ("train", "val", "test"):
        recs = [r for r in records if r["split"] == split]
        for k in range(0, len(recs), shard_size):
            path = out / "shards" / f"{split}-{k // shard_size:06d}.tar"
            tmp = path.with_name(path.name + ".tmp")
            with wds.TarWriter(str(tmp)) as sink:
                for r in recs[k:k + shard_size]:
                    wav, sr = sf.read(out / r["audio"], dtype="float32")
                    buf = io.BytesIO()
                    sf.write(buf, wav, sr, format="FLAC")
                    meta = {key: v for key, v in r.items() if key != "audio"}
                    sink.write({"__key__": r["id"], "flac": buf.getvalue(), "json": json.dumps(meta).encode()})
            os.replace(tmp, path)


if __name__ == "__main__":
    main()
