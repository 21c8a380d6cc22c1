"""Where the TTS error comes from (tasks/tts/analysis.py, the new options of ``gf evaluate --task tts``): the word
alignment and the errors by position after the prompt, the boundary jump, reference durations, prompts from another
utterance of the same speaker, and the refusals. No trained model: a tiny untrained TTSFlowModule, a fake vocoder
and a fake ASR judge stand in where the evaluation needs them."""

from __future__ import annotations

import argparse
import json
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from datamodules.audio import MelFrontend, save_audio
from datamodules.mel import align_to_frames
from gf.nets.voicebox import VoiceboxNet
from tasks.tts.analysis import align_words, boundary_jump, errors_per_word, position_errors, split_error_rate
from tasks.tts.asr import utterance_errors
from tasks.tts.evaluate import TTSTask, build_items, prompt_partner
from tasks.tts.module import TTSFlowModule

M = 8
FE = MelFrontend(n_mels=M)  # 16 kHz, hop 256: 62.5 frames a second


pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------------------------- alignment

def test_alignment_of_a_substitution_deletion_and_insertion():
    assert align_words("a b c d".split(), "a x c d".split()) == [("equal", 0, 0), ("sub", 1, 1), ("equal", 2, 2),
                                                                 ("equal", 3, 3)]
    assert align_words("a b c d".split(), "a c d".split()) == [("equal", 0, 0), ("del", 1, None), ("equal", 2, 1),
                                                               ("equal", 3, 2)]
    assert align_words("a b c".split(), "a b x c".split()) == [("equal", 0, 0), ("equal", 1, 1), ("ins", None, 2),
                                                               ("equal", 2, 3)]
    assert align_words([], ["x"]) == [("ins", None, 0)] and align_words(["a"], []) == [("del", 0, None)]
    assert align_words([], []) == []


@pytest.mark.parametrize("ref, hyp, errors", [
    ("a b c d", "a x c d", [0, 1, 0, 0]),          # substitution: on its word
    ("a b c d", "a c d", [0, 1, 0, 0]),            # deletion: on its word
    ("a b c", "x a b c", [1, 0, 0]),               # insertion at the start: the first word is the nearest
    ("a b c", "a b x c", [0, 1, 0]),               # in the middle, as near to b as to c: the word before it
    ("a b c", "a x y b c", [1, 1, 0]),             # two in the middle: x is nearer a, y nearer b
    ("a b c", "a b c x", [0, 0, 1]),               # at the end: the last word
    ("a b c d e", "", [1, 1, 1, 1, 1]),            # empty transcript: every word deleted
    ("a b c", "x y z", [1, 1, 1]),
])
def test_errors_counted_on_the_reference_words(ref, hyp, errors):
    assert errors_per_word(ref.split(), hyp.split()) == (errors, 0)


def test_empty_reference_and_both_empty():
    assert errors_per_word([], ["x", "y"]) == ([], 2)
    assert position_errors("", "x y", 3) == {"first_errors": 2, "first_words": 0, "rest_errors": 0, "rest_words": 0}
    assert position_errors("", "", 3) == {"first_errors": 0, "first_words": 0, "rest_errors": 0, "rest_words": 0}
    assert position_errors("a b c d e", "", 3) == {"first_errors": 3, "first_words": 3, "rest_errors": 2,
                                                   "rest_words": 2}


def test_first_and_rest_per_utterance_and_over_the_corpus():
    # "a b c d e" heard as "a x c d": b substituted (word 1), e deleted (word 4); "f g" heard "f g h": h inserted
    # after g (word 1). First 3 words: (1 + 1) errors over (3 + 2) words; the rest: 1 error over 2 words (d e)
    first, rest, per = split_error_rate(["a b c d e", "f g"], ["a x c d", "f g h"], 3)
    assert per == [{"first_errors": 1, "first_words": 3, "rest_errors": 1, "rest_words": 2},
                   {"first_errors": 1, "first_words": 2, "rest_errors": 0, "rest_words": 0}]
    assert first == pytest.approx(0.4) and rest == pytest.approx(0.5)
    first, rest, _ = split_error_rate(["a b"], ["a b"], 3)
    assert first == 0.0 and rest is None                              # no word after the first 3: undefined
    # insertions at the very start count on the first words: "x y a b c d" against "a b c d", N = 1
    assert position_errors("a b c d", "x y a b c d", 1)["first_errors"] == 2
    # normalised like the WER: case and punctuation do not count, numbers are spelled out
    assert position_errors("Beta, Gamma! 2 cats", "beta gamma two cats", 1)["first_errors"] == 0
    with pytest.raises(ValueError, match="2 references but 1"):
        split_error_rate(["a", "b"], ["a"], 3)


def test_first_plus_rest_is_the_edit_distance_of_the_wer():
    rng = random.Random(0)
    vocab = list("abcde")
    for _ in range(200):
        ref = [rng.choice(vocab) for _ in range(rng.randint(0, 7))]
        hyp = [rng.choice(vocab) for _ in range(rng.randint(0, 7))]
        p = position_errors(ref, hyp, rng.randint(1, 4))
        assert p["first_errors"] + p["rest_errors"] == utterance_errors(" ".join(ref), " ".join(hyp),
                                                                        normalize=False)[0], (ref, hyp)
        assert p["first_words"] + p["rest_words"] == len(ref)


# ----------------------------------------------------------------------------------------------- boundary

def test_boundary_jump_of_a_step_and_of_a_ramp():
    tp, T = 5, 12
    k = np.arange(T, dtype=np.float64)
    step = np.zeros((T, 2))
    # prompt: 0; generated: 1 + 0.1 (k - tp) in bin 0 and 2 + 0.3 (k - tp) in bin 1. The jump at tp is (1 + 2) / 2
    # = 1.5 over bins; the usual change (0.1 + 0.3) / 2 = 0.2; the ratio 7.5 (not the mean of 10 and 6.67)
    step[tp:, 0] = 1 + 0.1 * (k[tp:] - tp)
    step[tp:, 1] = 2 + 0.3 * (k[tp:] - tp)
    assert boundary_jump(step, tp) == pytest.approx(7.5)
    assert boundary_jump(torch.from_numpy(step).float(), tp) == pytest.approx(7.5, rel=1e-5)  # a tensor too
    ramp = np.stack([0.2 * k, -0.5 * k + 3], axis=1)
    assert boundary_jump(ramp, tp) == pytest.approx(1.0)
    assert boundary_jump(ramp, 0) is None and boundary_jump(ramp, T - 1) is None  # no prompt / one generated frame
    assert boundary_jump(np.ones((T, 2)), tp) is None                  # nothing changes in the generated part
    with pytest.raises(ValueError, match=r"\(T, M\)"):
        boundary_jump(np.zeros(T), tp)


# ----------------------------------------------------------------------------------------------- the corpus

# phones end at these frames (times = frames / 62.5, so the frame of every boundary is exact)
BOUNDS = {"a1": [12, 25, 37, 50, 62, 76], "a2": [10, 20, 30, 40, 50, 60, 70, 80], "b1": [12, 25, 37, 50, 62, 76],
          "a3": [15, 30, 45, 60, 75, 90]}
SPEAKER = {"a1": "A", "b1": "B", "a2": "A", "a3": "A"}
WORDS = ["alpha", "beta", "gamma", "delta"]


def _utterance(tmp_path: Path, uid: str):
    from datamodules.mel import Utterance

    bounds = BOUNDS[uid]
    frames = bounds[-1]
    wav = 0.1 * torch.randn((frames - 1) * FE.hop_length, generator=torch.Generator().manual_seed(len(uid) + frames))
    path = tmp_path / f"{uid}.wav"
    save_audio(path, wav, FE.sample_rate)
    t = [0.0] + [b / FE.frames_per_second for b in bounds]
    phones = [(f"p{i % 6}", t[i], t[i + 1]) for i in range(len(bounds))]
    words = [(WORDS[w], t[2 * w], t[2 * w + 2]) for w in range(len(bounds) // 2)]  # two phones a word
    return Utterance(id=uid, audio=str(path), text=" ".join(w for w, _, _ in words), speaker=SPEAKER[uid],
                     phones=phones, words=words, split="test", extra={"voice": SPEAKER[uid]})


@pytest.fixture
def utts(tmp_path):
    return [_utterance(tmp_path, u) for u in ("a1", "b1", "a2", "a3")]  # manifest order


def _meta(manifest="none"):
    return {"frontend": FE.to_dict(), "vocab": ["<pad>", "<unk>"] + [f"p{i}" for i in range(6)],
            "mel_mean": [0.5] * M, "mel_std": [2.0] * M, "manifest": manifest, "speakers_test": ["A", "B"]}


def _module(manifest="none"):
    torch.manual_seed(0)
    net = VoiceboxNet(n_mels=M, num_phones=16, d_model=16, num_layers=2, num_heads=2, conv_pos_kernel=3,
                      conv_pos_groups=4)
    m = TTSFlowModule(net, duration_dim=16, duration_layers=1, duration_heads=2)
    m.set_meta(_meta(manifest))
    return m.eval()


def test_reference_durations_are_the_alignment(utts):
    m = _module()
    a1 = utts[0]
    # a1: 76 frames, phones ending at frames 12 25 37 50 62 (76): by hand 12 13 12 13 12 14
    assert [int(d) for d in align_to_frames(a1.phones, 76, FE)] == [12, 13, 12, 13, 12, 14]
    items, skipped = build_items(m, utts, "continuation", 0.5, reference_durations=True)
    assert skipped == []
    it = items[0]
    # a 0.5 s prompt ends with "alpha" at 0.4 s (frame 25): its two phones; the rest ("beta gamma") is spoken
    assert it.reference == "beta gamma" and it.prompt.durations == [12, 13] and it.gt_start_frame == 25
    assert it.durations == [12, 13, 12, 13, 12, 14]          # the prompt's, then the remaining phones' reference
    assert len(it.durations) == len(it.prompt.phone_ids) + len(it.text_phones)
    a2 = items[2]
    assert a2.durations == [10] * 8 and a2.prompt.durations == [10, 10] and a2.reference == "beta gamma delta"
    text_only, _ = build_items(m, utts, "text-only", 0.5, reference_durations=True)
    assert [x.durations for x in text_only] == [[12, 13, 12, 13, 12, 14], [12, 13, 12, 13, 12, 14], [10] * 8,
                                                [15] * 6]
    plain, _ = build_items(m, utts, "text-only", 0.5)
    assert all(x.durations is None for x in plain)            # only when asked


def test_prompt_from_the_next_utterance_of_the_speaker(utts):
    m = _module()
    by_id = {u.id: u for u in utts}
    assert prompt_partner(by_id["a1"], utts).id == "a2"
    assert prompt_partner(by_id["a2"], utts).id == "a3"
    assert prompt_partner(by_id["a3"], utts).id == "a1"      # wraps
    assert prompt_partner(by_id["b1"], utts) is None          # B has one utterance
    items, skipped = build_items(m, utts, "continuation", 0.5, reference_durations=True, prompt_source="other")
    assert [(it.utterance_id, it.prompt_audio_id) for it in items] == [("a1", "a2"), ("a2", "a3"), ("a3", "a1")]
    assert len(skipped) == 1 and skipped[0].startswith("b1:") and "no other utterance" in skipped[0]
    a1 = items[0]
    # the whole of a1 is spoken and scored after a2's prompt (its first word: 2 phones, 10 + 10 frames)
    assert a1.reference == by_id["a1"].text == "alpha beta gamma" and a1.gt_start_frame == 0
    assert a1.text_phones == [p for p, _, _ in by_id["a1"].phones]
    assert a1.prompt.durations == [10, 10] and a1.prompt.mel.shape[0] == 20
    assert a1.durations == [10, 10] + [12, 13, 12, 13, 12, 14]
    # a3's prompt is a1's first word (0.4 s, frames 12 + 13)
    assert items[2].prompt.durations == [12, 13] and items[2].durations == [12, 13] + [15] * 6
    # the prompts come from the pool (the whole split), not only from the utterances evaluated
    only, skipped = build_items(m, utts[:1], "continuation", 0.5, prompt_source="other", pool=utts)
    assert [it.prompt_audio_id for it in only] == ["a2"] and skipped == []
    alone, skipped = build_items(m, utts[:1], "continuation", 0.5, prompt_source="other")
    assert alone == [] and "no other utterance" in skipped[0]


def test_build_items_refuses_reference_durations_and_other_prompts_for_texts(utts):
    m = _module()
    with pytest.raises(ValueError, match="--durations"):
        build_items(m, utts, "text-only", 0.5, texts=["hello there"], phonemize=lambda s: ["p0"],
                    reference_durations=True)
    with pytest.raises(ValueError, match="--prompt-source"):
        build_items(m, utts, "continuation", 0.5, texts=["hello there"], phonemize=lambda s: ["p0"],
                    prompt_source="other")


# ----------------------------------------------------------------------------------------------- the task

class FakeJudge:
    """Hears the same words in everything."""

    def __init__(self, text="beta gamma"):
        self.text = text

    def transcribe(self, wav, sr):
        return self.text


def _task(tmp_path, utts, *argv):
    """A TTSTask with a tiny untrained module over a manifest of ``utts``, set up as ``gf evaluate`` would."""
    from gf.distributed import current

    manifest = tmp_path / "manifest.jsonl"
    manifest.write_text("".join(json.dumps({"id": u.id, "audio": Path(u.audio).name, "text": u.text,
                                            "speaker": u.speaker, "phones": [list(p) for p in u.phones],
                                            "words": [list(w) for w in u.words], "split": "test",
                                            "voice": u.speaker}) + "\n" for u in utts))
    parser = argparse.ArgumentParser()
    TTSTask.add_arguments(parser)
    args = parser.parse_args(["--ckpt", str(tmp_path / "ckpt"), "--guidance", "1", "--solver", "euler",
                              "--nfe", "1", "--out", str(tmp_path / "res"), "--no-progress", "--prompt-seconds", "0.5",
                              *argv])
    task = TTSTask()
    task.args, task.ctx, task.device = args, current(), torch.device("cpu")
    task.setup()
    task.module = _module(str(manifest))
    task.ckpt, task.checkpoints, task._own_solvers, task._checked = tmp_path / "ckpt", [(tmp_path / "ckpt", None)], \
        None, False
    task._specs = None
    cells = list(task.cells())
    task.judge = FakeJudge()
    task.vocoder = lambda mel: torch.zeros(mel.shape[0] * FE.hop_length)
    return task, cells


def test_cells_key_durations_and_prompt_source(tmp_path, utts):
    from gf.evaluation.table import ResultTable

    task, cells = _task(tmp_path, utts, "--mode", "continuation,text-only", "--durations", "predicted,reference",
                        "--prompt-source", "same,other")
    def setting(c, name):  # written in every row; keyed (fields) only away from its default (info)
        assert not (name in c.fields and name in c.info)
        return c.fields.get(name, c.info.get(name))

    got = [(c.fields["mode"], setting(c, "durations"), setting(c, "prompt_source")) for c in cells]
    assert got == [("continuation", "predicted", "same"), ("continuation", "reference", "same"),
                   ("continuation", "predicted", "other"), ("continuation", "reference", "other"),
                   ("text-only", "predicted", None), ("text-only", "reference", None)]
    assert setting(cells[-1], "prompt_source") is None and setting(cells[0], "first_words") == 3
    # the defaults are not keyed, so rows made before these options existed still match
    assert not {"durations", "prompt_source", "first_words"} & set(cells[0].fields)
    assert cells[3].fields["durations"] == "reference" and cells[3].fields["prompt_source"] == "other"
    keys = {ResultTable.key({}, c.specs[0], task="tts", **c.fields, **c.hidden) for c in cells}
    assert len(keys) == len(cells)                            # --resume never mixes them
    other = cells[2].data[0]
    assert other.source == "other" and [it.utterance_id for it in other.items] == ["a1", "a2", "a3"]
    assert len(other.skipped) == 1 and "b1" in other.skipped[0]
    assert cells[2].info["skipped"] == 1 and cells[0].info["skipped"] == 0


def test_the_synthesis_gets_the_reference_durations_and_rows_have_the_analysis(tmp_path, utts):
    task, cells = _task(tmp_path, utts, "--mode", "continuation,text-only", "--durations", "predicted,reference",
                        "--prompt-source", "same,other", "--first-words", "1")
    module = task.module
    calls = []
    synthesize = module.synthesize

    def spy(phone_ids, prompts=None, **kw):
        out = synthesize(phone_ids, prompts, **kw)
        calls.append((kw.get("durations"), out.durations, [m.shape[0] for m in out.mels]))
        return out

    module.synthesize = spy
    by_key = {(c.fields["mode"], {**c.info, **c.fields}["durations"], {**c.info, **c.fields}.get("prompt_source")): c
              for c in cells}
    task.prov, task.tables = {"weights_sha256": "0" * 64}, {}
    for c in cells:
        task._run_cell(c)  # measure, then the row (fields, values) into its table
    rows = {(r["mode"], r["durations"], r.get("prompt_source")): r for t in task.tables.values() for r in t.rows}
    assert list(rows) == list(by_key)
    for name, table in task.tables.items():
        task.finish(table, name)
    written = json.loads((tmp_path / "res_continuation.json").read_text())
    assert [(r["durations"], r["prompt_source"], r["first_words"]) for r in written] == [
        ("predicted", "same", 1), ("reference", "same", 1), ("predicted", "other", 1), ("reference", "other", 1)]
    assert all(r["wer_first"] is not None for r in written)
    # a similarity figure per group (the default's name as before)
    assert sorted(f.name for f in tmp_path.glob("res_continuation_similarity*.png")) == [
        "res_continuation_similarity.png", "res_continuation_similarity_durations-reference.png",
        "res_continuation_similarity_durations-reference_prompt-other.png",
        "res_continuation_similarity_prompt-other.png"]
    assert (tmp_path / "res_continuation_mels.png").is_file() and (tmp_path / "res_text-only_mels.png").is_file()
    want = {("continuation", "reference", "same"): [[12, 13, 12, 13, 12, 14], [12, 13, 12, 13, 12, 14], [10] * 8,
                                                    [15] * 6],
            ("continuation", "reference", "other"): [[10, 10, 12, 13, 12, 13, 12, 14], [15, 15] + [10] * 8,
                                                     [12, 13] + [15] * 6],
            ("text-only", "reference", None): [[12, 13, 12, 13, 12, 14], [12, 13, 12, 13, 12, 14], [10] * 8,
                                               [15] * 6]}
    for (key, (given, used, frames)) in zip(by_key, calls):
        if key[1] == "predicted":
            assert given is None, key
        else:
            assert given == want[key] and used == want[key], key
            assert frames == [sum(d) for d in want[key]], key    # the ground truth's length
    # the continuation rows: the analysis columns, with the floor's; text-only rows have none
    same = rows[("continuation", "reference", "same")]
    for col in ("wer_first", "wer_rest", "floor_first", "floor_rest", "boundary_jump", "floor_boundary_jump"):
        assert col in same, col
    # the judge hears "beta gamma": the same-prompt references are "beta gamma" (a1, b1, a3) and "beta gamma delta"
    # (a2): no error on the first word of each (4 words), one deletion (delta) on the rest (1 + 1 + 2 + 1 words)
    assert same["first_words"] == 1 and same["durations"] == "reference" and same["prompt_source"] == "same"
    assert same["wer_first"] == 0.0 and same["wer_rest"] == pytest.approx(0.2)
    assert same["floor_first"] == 0.0 and same["floor_rest"] == pytest.approx(0.2)  # the same judge on the truth
    assert same["boundary_jump"] > 0 and same["floor_boundary_jump"] > 0
    other = rows[("continuation", "predicted", "other")]
    assert other["n"] == 3 and other["floor_boundary_jump"] is None  # no prompt boundary in the whole utterance
    assert other["wer_first"] is not None and other["boundary_jump"] > 0
    assert "wer_first" not in rows[("text-only", "reference", None)]
    # the per-utterance files: in their group's folder, with the errors by position and the jump
    audio = tmp_path / "res_continuation_audio"
    assert sorted(d.name for d in audio.iterdir()) == ["durations-reference_prompt-other_w1", "durations-reference_w1",
                                                       "prompt-other_w1", "w1"]
    meta = json.loads((audio / "prompt-other_w1" / "0000.txt").read_text())
    assert meta["prompt"] == "a2" and meta["utterance"] == "a1" and meta["prompt_source"] == "other"
    assert meta["text"] == "alpha beta gamma" and meta["durations"] == "predicted"
    # "alpha beta gamma" heard as "beta gamma": alpha deleted, the first word
    assert (meta["first_errors"], meta["first_words"], meta["rest_errors"], meta["rest_words"]) == (1, 1, 0, 2)
    assert meta["boundary_jump"] > 0
    assert not (tmp_path / "res_text-only_audio" / "w1" / "0000.txt").read_text().count("first_errors")


# ----------------------------------------------------------------------------------------------- refusals

@pytest.mark.parametrize("argv, needle", [
    (["--durations", "reference"], "--durations"),
    (["--durations", "predicted,reference"], "--durations"),
    (["--mode", "continuation", "--prompt-source", "other"], "--prompt-source"),
])
def test_texts_refuse_reference_durations_and_other_prompts(tmp_path, capsys, argv, needle):
    from gf.cli import main

    texts = tmp_path / "texts.txt"
    texts.write_text("We walked home.\n")
    missing = tmp_path / "no_such_run"
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--task", "tts", "--ckpt", str(missing), "--texts", str(texts), *argv])
    msg = e.value.code if isinstance(e.value.code, str) else capsys.readouterr().err
    assert needle in msg and "--texts" in msg and str(missing) not in msg   # refused before the checkpoint is read


@pytest.mark.parametrize("argv, needle", [
    (["--durations", "oracle"], "--durations"),
    (["--prompt-source", "elsewhere"], "--prompt-source"),
    (["--first-words", "0"], "--first-words"),
    (["--durations", "predicted,reference", "--duration-scale", "1.2"], "--duration-scale 1.2"),
])
def test_bad_values_name_their_option(tmp_path, capsys, argv, needle):
    from gf.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--task", "tts", "--ckpt", str(tmp_path / "no_such_run"), *argv])
    msg = e.value.code if isinstance(e.value.code, str) else capsys.readouterr().err
    assert needle in msg
