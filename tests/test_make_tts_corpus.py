"""tools/make_tts_corpus.py on a tiny eSpeak corpus: manifest fields, wavs, exact alignments, zero-shot splits,
determinism, webdataset shards, the sentence filter and the errors that name what is wrong."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from tests.tool_modules import load_tool

pytest.importorskip("espeakng_loader")
sf = pytest.importorskip("soundfile")
torch = pytest.importorskip("torch")

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "make_tts_corpus.py"
mk = load_tool("make_tts_corpus")

SENTENCES = ROOT / "tasks" / "tts" / "sentences.txt"
TINY = ["--texts", str(SENTENCES), "--utterances", "12", "--val-utterances", "3", "--test-utterances", "4",
        "--train-variants", "m1,m2", "--test-variants", "m3", "--pitches", "50", "--rates", "175",
        "--shard-size", "5", "--no-progress"]
SR = 16000
FIELDS = ("id", "audio", "text", "speaker", "split", "phones", "words", "duration")
TOL = 1e-3  # 1 ms


def run_main(out, *extra) -> dict:
    """``main`` quietly, restoring torch's thread count (the tool sets it to 1)."""
    threads = torch.get_num_threads()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            return mk.main(["--out", str(out), *TINY, *map(str, extra)])
    finally:
        torch.set_num_threads(threads)


def sentences_of(text: str) -> list[str]:
    """The sentences a record's text is made of (a test utterance may speak several in a row)."""
    return mk.split_sentences(text)


def read_manifest(out) -> list[dict]:
    return [json.loads(line) for line in (Path(out) / "manifest.jsonl").read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("tts_corpus")
    summary = run_main(out)
    return out, summary, read_manifest(out)


# ----------------------------------------------------------------------------------------------- the corpus
def test_summary_and_manifest_fields(corpus):
    out, summary, recs = corpus
    assert summary["utterances"] == {"train": 12, "val": 3, "test": 4}
    assert summary["sample_rate"] == SR and summary["source"] == str(SENTENCES)
    assert summary["train_variants"] == ["m1", "m2"] and summary["test_variants"] == ["m3"]
    assert json.loads((out / "corpus.json").read_text()) == summary
    assert len(recs) == 19
    assert len({r["id"] for r in recs}) == len(recs)
    for r in recs:
        for k in FIELDS:
            assert k in r, (r["id"], k)
        assert r["split"] in ("train", "val", "test")
        assert r["id"].startswith(r["split"] + "-")
        assert r["speaker"] == f"{r['voice']}-p{r['pitch']}-r{r['rate']}"
        assert r["phones"] and r["words"] and r["duration"] > 0.5
        parts = sentences_of(r["text"])
        assert len(parts) == (summary.get("test_join", 1) if r["split"] == "test" else 1), r["text"]
        assert all(mk.clean_sentence(t) == t for t in parts), r["text"]
    assert not list(out.rglob("*.tmp"))  # every atomic write was renamed


def test_wavs_are_16k_mono_and_match_duration(corpus):
    out, _, recs = corpus
    for r in recs:
        path = out / r["audio"]
        assert path.is_file(), path
        assert Path(r["audio"]).parts[:2] == ("wavs", r["split"])
        info = sf.info(str(path))
        assert info.samplerate == SR and info.channels == 1 and info.subtype == "PCM_16"
        assert abs(info.frames / SR - r["duration"]) < 1e-4, r["id"]
        wav, _ = sf.read(str(path), dtype="float32")
        assert np.abs(wav).max() > 0.01  # speech, not silence


def test_phones_are_contiguous_and_cover_the_audio(corpus):
    _, _, recs = corpus
    for r in recs:
        phones = r["phones"]
        assert all(isinstance(p, str) and p for p, _, _ in phones)
        assert phones[0][1] == 0.0
        for (_, s, e), (_, s2, _) in zip(phones, phones[1:]):
            assert e > s and s2 == e, (r["id"], phones)
        assert phones[-1][2] > phones[-1][1]
        assert abs(phones[-1][2] - r["duration"]) <= TOL, (r["id"], phones[-1], r["duration"])


def test_words_are_in_order_within_the_audio(corpus):
    _, _, recs = corpus
    for r in recs:
        words = r["words"]
        assert words and all(w.strip() for w, _, _ in words)
        for w, s, e in words:
            assert 0.0 <= s < e <= r["duration"] + TOL, (r["id"], w, s, e)
        for (_, s, e), (_, s2, _) in zip(words, words[1:]):
            assert s2 > s and s2 >= e - TOL, (r["id"], words)
        assert words[0][1] <= r["phones"][1][1]  # the first word starts with the first phones
        assert abs(words[-1][2] - r["duration"]) <= TOL


def test_words_are_the_texts_words(corpus):
    _, _, recs = corpus
    # eSpeak's word events group some tokens ("in the"); joined, the intervals' words are the text's tokens
    bad = [(r["id"], r["text"], [w for w, _, _ in r["words"]]) for r in recs
           if " ".join(w for w, _, _ in r["words"]).split() != r["text"].split()]
    assert not bad, bad


def test_zero_shot_splits(corpus):
    _, _, recs = corpus
    by = {s: [r for r in recs if r["split"] == s] for s in ("train", "val", "test")}
    train_voices = {r["voice"] for r in by["train"]}
    assert train_voices <= {"m1", "m2"}
    assert {r["voice"] for r in by["val"]} <= {"m1", "m2"}
    assert {r["voice"] for r in by["test"]} == {"m3"}
    assert not {r["voice"] for r in by["test"]} & train_voices
    assert not {r["speaker"] for r in by["test"]} & {r["speaker"] for r in by["train"]}
    sents = {k: {t for r in v for t in sentences_of(r["text"])} for k, v in by.items()}
    assert not sents["val"] & sents["train"]
    assert not sents["test"] & sents["train"]
    assert not sents["test"] & sents["val"]
    assert all(len(t.split()) >= 9 for t in sents["test"])  # long enough to continue a prompt


def _run_tool(out, *extra) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    subprocess.run([sys.executable, str(TOOL), "--out", str(out), *TINY, *map(str, extra)], check=True,
                   capture_output=True, env=env, timeout=300)


def test_same_arguments_same_corpus_other_seed_differs(corpus, tmp_path):
    """As a user runs it (a fresh process each time): byte-identical; another seed: another corpus."""
    out, _, _ = corpus
    a, b = tmp_path / "a", tmp_path / "b"
    _run_tool(a)
    _run_tool(b)
    assert (a / "manifest.jsonl").read_bytes() == (b / "manifest.jsonl").read_bytes()
    for r in read_manifest(a):
        assert (a / r["audio"]).read_bytes() == (b / r["audio"]).read_bytes(), r["id"]
    other = tmp_path / "seed1"
    summary = run_main(other, "--seed", 1)
    assert summary["seed"] == 1
    assert (other / "manifest.jsonl").read_bytes() != (a / "manifest.jsonl").read_bytes()
    assert [r["text"] for r in read_manifest(other)] != [r["text"] for r in read_manifest(a)]


def test_shards_hold_every_sample(corpus):
    wds = pytest.importorskip("webdataset")
    out, _, recs = corpus
    shards = sorted((out / "shards").glob("*.tar"))
    names = [p.name for p in shards]
    assert names == ["test-000000.tar", "train-000000.tar", "train-000001.tar", "train-000002.tar",
                     "val-000000.tar"]
    by_id = {r["id"]: r for r in recs}
    seen = []
    for shard in shards:
        split = shard.name.split("-")[0]
        with tarfile.open(shard) as tf:
            members = sorted(m.name for m in tf.getmembers())
        keys = sorted({m.rsplit(".", 1)[0] for m in members})
        assert members == sorted([f"{k}.flac" for k in keys] + [f"{k}.json" for k in keys]), members
        assert 1 <= len(keys) <= 5
        for sample in wds.WebDataset(str(shard), shardshuffle=False):
            key = sample["__key__"]
            assert set(sample) >= {"flac", "json"}
            meta = json.loads(sample["json"])
            assert meta["id"] == key and meta["split"] == split
            rec = by_id[key]
            assert meta == {k: v for k, v in rec.items() if k != "audio"}
            wav, sr = sf.read(io.BytesIO(sample["flac"]), dtype="float32")
            ref, _ = sf.read(str(out / rec["audio"]), dtype="float32")
            assert sr == SR and wav.shape == ref.shape and np.array_equal(wav, ref)  # lossless, 16-bit both
            seen.append(key)
    assert sorted(seen) == sorted(by_id)
    # the manifest's order within a split is the shard order
    for split in ("train", "val", "test"):
        ids = [r["id"] for r in recs if r["split"] == split]
        assert [k for k in seen if k.startswith(split + "-")] == ids


# ----------------------------------------------------------------------------------------------- sentences
@pytest.mark.parametrize("raw, expected", [
    ("The cat sat on the mat.", "The cat sat on the mat."),
    ("  The   cat sat\ton the mat.  ", "The cat sat on the mat."),
    ("I'm going home for the weekend.", "I'm going home for the weekend."),
    ("I\u2019m going home for the weekend.", "I'm going home for the weekend."),
    ("Yesterday I said I'll call you back.", "Yesterday I said I'll call you back."),
    ("One two three four five.", "One two three four five."),                       # 5 words: the minimum
    (" ".join(["Word"] + ["word"] * 15) + ".", " ".join(["Word"] + ["word"] * 15) + "."),  # 16: the maximum
    ("Is it raining outside today?", "Is it raining outside today?"),
    ("Well, we could try it again!", "Well, we could try it again!"),
    ("I have 3 apples in my bag.", None),                      # digits
    ("We met in 1999 at the market.", None),
    ("Yesterday I met John at the market.", None),             # a name mid-sentence
    ("We flew to Paris last summer together.", None),
    ("Too short here.", None),                                 # 3 words
    ("Four words only here.", None),
    (" ".join(["Word"] + ["word"] * 16) + ".", None),          # 17 words
    ("The NASA team launched a rocket today.", None),          # all-caps words
    ("HELLO there my good old friend.", None),
    ("the cat sat on the mat.", None),                         # no capital first
    ("The cat sat on the mat", None),                          # no final punctuation
    ("The cat sat on the mat \"again\".", None),               # quotes
    ("Wait -- what did you say there?", None),
    ("The cat sat on the mat .", None),
    ("The price was fifty % off today.", None),
    ("", None),
])
def test_clean_sentence(raw, expected):
    assert mk.clean_sentence(raw) == expected


def test_load_sentences_filters_and_dedups(tmp_path):
    f = tmp_path / "s.txt"
    f.write_text("The cat sat on the mat.\nthe cat.\nTHE CAT SAT ON THE MAT NOW.\n"
                 "The  cat sat on the mat.\nThe Cat sat on the mat.\nWe walked home along the river.\n")
    sentences, source = mk.load_sentences(str(f))
    assert sentences == ["The cat sat on the mat.", "We walked home along the river."]
    assert source == str(f)


def _plan_args(*extra) -> argparse.Namespace:
    """The tool's arguments, converted as ``main`` converts them."""
    args = mk.parse_args(["--out", "unused", "--utterances", "40", "--val-utterances", "6", "--test-utterances", "8",
                          "--train-variants", "m1,m2", "--test-variants", "m3", "--pitches", "50", "--rates", "175",
                          *extra])
    args.train_variants, args.test_variants = args.train_variants.split(","), args.test_variants.split(",")
    args.pitches, args.rates = [int(v) for v in args.pitches.split(",")], [int(v) for v in args.rates.split(",")]
    return args


def test_plan_holds_out_sentences_and_speakers():
    sentences, _ = mk.load_sentences(str(SENTENCES))
    items = mk.plan(_plan_args(), sentences)
    assert items == mk.plan(_plan_args(), list(reversed(sentences)))  # the input order does not matter
    assert items != mk.plan(_plan_args("--seed", "1"), sentences)
    by = {s: [it for it in items if it["split"] == s] for s in ("train", "val", "test")}
    assert [len(by[s]) for s in ("train", "val", "test")] == [40, 6, 8]
    assert [it["index"] for it in by["test"]] == list(range(8))
    texts = {s: {t for it in v for t in sentences_of(it["text"])} for s, v in by.items()}
    assert set().union(*texts.values()) <= set(sentences)
    assert not texts["train"] & texts["val"] and not texts["train"] & texts["test"]
    assert not texts["val"] & texts["test"]
    assert all(len(t.split()) >= 9 for t in texts["test"])
    assert {it["speaker"].variant for it in by["test"]} == {"m3"}
    assert {it["speaker"].variant for it in by["train"] + by["val"]} <= {"m1", "m2"}
    with pytest.raises(ValueError, match="too few"):
        mk.plan(_plan_args(), sentences[:5])


# ----------------------------------------------------------------------------------------------- errors
def test_missing_texts_file(tmp_path):
    missing = tmp_path / "nope.txt"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        mk.main(["--out", str(tmp_path / "o"), "--texts", str(missing), "--no-progress"])
    assert not (tmp_path / "o" / "manifest.jsonl").exists()


def test_overlapping_variants(tmp_path):
    with pytest.raises(SystemExit) as e:
        mk.main(["--out", str(tmp_path / "o"), *TINY, "--train-variants", "m1,m2", "--test-variants", "m2,m3"])
    msg = str(e.value)
    assert "m2" in msg and "m3" not in msg and "--test-variants" in msg


def test_texts_without_usable_sentences(tmp_path):
    f = tmp_path / "bad.txt"
    f.write_text("hello\nI have 3 apples in my bag.\nTHE END OF THE STORY IS HERE.\nToo short.\n")
    with pytest.raises(ValueError, match=re.escape(str(f))):
        mk.main(["--out", str(tmp_path / "o"), "--texts", str(f), "--no-progress"])
