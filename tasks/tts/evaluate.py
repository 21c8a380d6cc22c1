"""``gf evaluate --task tts``: WER of zero-shot TTS against the guidance weight (``tab:speech``), and ``gf sample``.

For each guidance weight ``w`` (``w = 1``: unguided) and mode it synthesises held-out sentences of held-out speakers
(the ``test`` split of the checkpoint's manifest, or ``--texts``), vocodes them, transcribes them with the ASR judge
(Whisper tiny.en, :mod:`tasks.tts.asr`) and reports the corpus word error rate:

* ``continuation``: the prompt is the first ``--prompt-seconds`` of the utterance, cut at the last word boundary
  before it; the model speaks the rest of the text. Only the continuation (after the prompt) is transcribed and
  scored, against the words after the cut.
* ``text-only``: no prompt; the whole text is spoken (durations from the duration model in both modes).

Where the error comes from (each a column of the rows and part of their key where it is an option):

* ``--durations predicted,reference``: ``reference`` synthesises with the utterance's own aligned durations (the
  manifest's phone alignment through :func:`datamodules.mel.align_to_frames`, as the ground truth): the gap to
  ``predicted`` is the duration model's share of the WER. Refused with ``--texts`` (no alignment).
* continuation: ``wer_first`` / ``wer_rest``, the corpus error rate on the first ``--first-words`` reference words
  after the prompt and on the others (a word alignment, :mod:`tasks.tts.analysis`), with ``floor_first`` /
  ``floor_rest`` of the ground truth; ``boundary_jump``, the mean level jump at the prompt's end relative to the
  usual frame-to-frame change of the generated part (1.0: none), with ``floor_boundary_jump`` of the ground truth.
* ``--prompt-source same,other``: ``other`` cuts the prompt from the next utterance of the same speaker (manifest
  order, wrapping) and speaks and scores the whole utterance after it (Voicebox's zero-shot setting); utterances of
  a speaker with no other utterance are left out with the reason. Its floor is the whole utterance's ground truth.

Every row carries the **floor**: the same utterances' ground-truth mels through the same vocoder and ASR (and
``floor_raw``: the ground-truth audio with no vocoder). Also per row: NFE, the real-time factor (synthesis seconds
/ generated audio seconds) without and with the vocoder, and, for continuation, the speaker similarity of the
generated continuation to its own prompt versus another held-out speaker's prompt (:mod:`tasks.tts.similarity`),
with the ground truth's as reference. Results per mode (default ``--out``: ``RUN/eval/tts``): a
:class:`gf.evaluation.ResultTable` ``{out}_{mode}.csv``/``.json`` written after every weight (``--resume``), every
utterance as ``{out}_{mode}_audio/{setting}/{i:04d}.wav`` with ``.txt`` (text, reference, transcript; in
continuation its errors on the first words and the rest and its boundary jump; ``{setting}`` starts with
``durations-reference_`` / ``prompt-other_`` for those groups), ``{out}_{mode}_mels.png`` and, for continuation,
``{out}_{mode}_similarity.png`` (``_similarity_{group}.png`` for the other groups). Progress bars follow the
ground-truth pass, the synthesis and the scoring.

Under ``torchrun`` the utterance batches (``--batch-size``; synthesis, vocoder, ASR) are split across the ranks and
gathered on rank 0, which computes the WER and writes every file; batch ``b``'s noise is seeded by
:func:`gf.seeds.eval_seed` ``(seed, "tts", first utterance)``, so the results equal one process's with the same
``--batch-size`` (timings aside).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from gf.distributed import current
from gf.evaluation.arguments import add_eval_arguments, add_sampler_arguments, sampling_specs
from gf.evaluation.provenance import data_digest
from gf.evaluation.sweep import load_module, resolve_checkpoint
from gf.evaluation.task import Cell, EvaluationTask, file_sha256
from gf.seeds import eval_seed, generator

__all__ = ["TTSTask", "EvalItem", "build_items", "prompt_cut", "prompt_partner"]

MODES = ("continuation", "text-only")
#: the columns a finished evaluation prints (one row per mode x setting)
#: the error split's settings at their defaults: written in every row, keyed only when they differ from these
_SPLIT_DEFAULTS = {"durations": "predicted", "prompt_source": "same", "first_words": 3}
_SUMMARY_COLUMNS = ["mode", "durations", "prompt_source", "w", "solver", "nfe", "time_grid", "temperature", "wer",
                    "floor", "floor_raw", "wer_first", "floor_first", "wer_rest", "floor_rest", "boundary_jump",
                    "floor_boundary_jump", "n", "rtf", "rtf_vocoder", "sim_prompt", "sim_other", "reused"]


@dataclass
class EvalItem:
    """One utterance to synthesise: the text phones, an optional prompt, and what ASR should hear."""

    index: int
    speaker: str
    reference: str            # the words the generated part should say
    text_phones: list[str]
    prompt: Any = None        # tasks.tts.module.Prompt
    prompt_audio_id: str | None = None
    gt_audio: str | None = None   # ground-truth wav (None for --texts)
    gt_start_frame: int = 0   # where the scored part of the ground truth starts (the prompt's end)
    voice: str = ""           # the speaker's voice (the "voice" field, else the speaker id): similarity baseline
    durations: list[int] | None = None  # the reference durations of the full sequence (prompt phones first)
    utterance_id: str | None = None     # the manifest utterance spoken (None for --texts)


PROMPT_SOURCES = ("same", "other")
DURATIONS = ("predicted", "reference")


def prompt_cut(words: list[tuple[str, float, float]], seconds: float) -> int:
    """The number of words in the prompt: the words that end by ``seconds`` (0 when none does)."""
    return sum(1 for _, _, end in words if end <= seconds + 1e-6)


def _frames_of(utt, frontend) -> tuple[torch.Tensor, list[int]]:
    from datamodules.audio import load_audio
    from datamodules.mel import align_to_frames

    wav = load_audio(utt.audio, frontend.sample_rate)
    mel = frontend.mel(wav)
    dur = align_to_frames(utt.phones, mel.shape[0], frontend)
    return mel, [int(d) for d in dur]


def _cut(module, utt, prompt_seconds: float, words_after: bool = True, phones_after: bool = True):
    """The prompt of ``utt``: its words that end by ``prompt_seconds`` (at a word boundary), with their phones'
    aligned durations. Returns ``(prompt, k words, j phones, all durations)``, or the reason there is none (a str).
    ``words_after`` / ``phones_after``: words / phones of ``utt`` must be left after the prompt (a prompt from
    another utterance leaves nothing of its own to speak, so it may be the whole utterance)."""
    from tasks.tts.module import Prompt

    if not utt.words:
        return f"{utt.id}: no word alignment (a prompt needs 'words' in the manifest)"
    k = prompt_cut(utt.words, prompt_seconds)
    if k == 0 or (words_after and k >= len(utt.words)):
        return (f"{utt.id}: no word boundary leaves both a prompt <= {prompt_seconds} s and words after it"
                if words_after else f"{utt.id}: no word ends within the prompt's {prompt_seconds} s")
    cut_s = utt.words[k - 1][2]
    mel, dur = _frames_of(utt, module.frontend)
    bounds = np.cumsum([0] + dur)
    # the first phone that starts at or after the word boundary: eSpeak's word events (and so word
    # boundaries) come up to ~60 ms before the word's first phone, so the nearest boundary can be one phone early
    j = next((i for i, (_, start, _) in enumerate(utt.phones) if start >= cut_s - 1e-4), len(utt.phones))
    if j == 0 or (phones_after and j >= len(dur)) or bounds[j] == 0:
        return f"{utt.id}: the prompt cut at {cut_s:.2f} s is not inside the phone alignment"
    tp = int(bounds[j])
    ids = module.phone_ids([p for p, _, _ in utt.phones[:j]])
    return Prompt(mel=module.normalize(mel[:tp]), phone_ids=ids, durations=dur[:j]), k, j, dur


def prompt_partner(utt, pool: list) -> Any | None:
    """The utterance whose prompt ``utt`` is spoken after with ``--prompt-source other``: the next utterance of the
    same speaker in ``pool`` (manifest order), wrapping; ``None`` when the speaker has no other one."""
    mine = [u for u in pool if u.speaker == utt.speaker]
    ids = [u.id for u in mine]
    if utt.id not in ids:
        return next((u for u in mine if u.id != utt.id), None)
    at = ids.index(utt.id)
    partner = mine[(at + 1) % len(mine)]
    return None if partner.id == utt.id else partner


def build_items(module, utts: list, mode: str, prompt_seconds: float, texts: list[str] | None = None,
                phonemize=None, reference_durations: bool = False, prompt_source: str = "same",
                pool: list | None = None) -> tuple[list[EvalItem], list[str]]:
    """The evaluation items of ``mode`` and the reasons utterances were left out (reported, never silent).

    ``reference_durations``: every item carries the utterance's own aligned durations (:func:`align_to_frames` of the
    manifest's phones, as the ground truth uses), of the full sequence: in continuation the prompt's followed by the
    remaining phones', in text-only all of the utterance's. ``prompt_source="other"`` (continuation): the prompt is
    cut from the next utterance of the same speaker in ``pool`` (default ``utts``; :func:`prompt_partner`) and the
    whole utterance is spoken after it and scored (Voicebox's zero-shot setting).
    """
    if prompt_source not in PROMPT_SOURCES:
        raise ValueError(f"--prompt-source must be among {PROMPT_SOURCES}, got {prompt_source!r}")
    if texts is not None and reference_durations:
        raise ValueError("--durations reference needs the utterances' own phone alignments, and --texts sentences "
                         "have none: use --durations predicted with --texts")
    if texts is not None and prompt_source == "other" and mode == "continuation":
        raise ValueError("--prompt-source other speaks a split utterance after another one's prompt; --texts "
                         "sentences are spoken after a prompt of another sentence already: use --prompt-source same "
                         "with --texts")
    items, skipped = [], []
    if texts is not None and phonemize is None:
        from tasks.tts.espeak import phonemize
    pool = utts if pool is None else pool
    n = len(texts) if texts is not None else len(utts)
    for i in range(n):
        utt = utts[i % len(utts)]
        if mode == "text-only":
            if texts is not None:
                items.append(EvalItem(i, utt.speaker, texts[i], phonemize(texts[i])))
            else:
                dur = _frames_of(utt, module.frontend)[1] if reference_durations else None
                items.append(EvalItem(i, utt.speaker, utt.text, [p for p, _, _ in utt.phones], gt_audio=utt.audio,
                                      durations=dur, utterance_id=utt.id))
            continue
        if prompt_source == "other":
            partner = prompt_partner(utt, pool)
            if partner is None:
                skipped.append(f"{utt.id}: speaker {utt.speaker} has no other utterance in the split to take a "
                               "prompt from (--prompt-source other)")
                continue
            cut = _cut(module, partner, prompt_seconds, words_after=False, phones_after=False)
            if isinstance(cut, str):
                skipped.append(f"{utt.id}: its prompt utterance {cut} (--prompt-source other)")
                continue
            prompt = cut[0]
            dur = prompt.durations + _frames_of(utt, module.frontend)[1] if reference_durations else None
            items.append(EvalItem(i, utt.speaker, utt.text, [p for p, _, _ in utt.phones], prompt, partner.id,
                                  gt_audio=utt.audio, gt_start_frame=0, durations=dur, utterance_id=utt.id))
            continue
        cut = _cut(module, utt, prompt_seconds, words_after=texts is None)
        if isinstance(cut, str):
            skipped.append(cut)
            continue
        prompt, k, j, dur = cut
        if texts is not None:
            items.append(EvalItem(i, utt.speaker, texts[i], phonemize(texts[i]), prompt, utt.id))
        else:
            rest = " ".join(w for w, _, _ in utt.words[k:])
            items.append(EvalItem(i, utt.speaker, rest, [p for p, _, _ in utt.phones[j:]], prompt, utt.id,
                                  gt_audio=utt.audio, gt_start_frame=sum(prompt.durations),
                                  durations=list(dur) if reference_durations else None, utterance_id=utt.id))
    voices = {u.speaker: str(u.extra.get("voice", u.speaker)) for u in list(utts) + list(pool)}
    for it in items:
        it.voice = voices.get(it.speaker, it.speaker)
    return items, skipped


def prompt_durations(predicted: list[int], frames: int) -> list[int] | None:
    """Durations in proportion to ``predicted`` that sum to ``frames``, each >= 1 (``None`` if frames < phones).

    Boundaries are rounded cumulatively (``b_i = round(frames * cumsum(d)_i / sum(d))``), so rounding errors do not
    pile up on the last phone; then each boundary is moved so that every phone keeps at least one frame.
    """
    n = len(predicted)
    if n == 0 or frames < n:
        return None
    total = float(sum(max(d, 0) for d in predicted)) or float(n)
    cum = np.cumsum([max(d, 0) if sum(predicted) > 0 else 1 for d in predicted])
    b = [int(round(frames * c / total)) for c in cum]
    b[-1] = frames
    for i in range(n):  # at least one frame each, and room left for the phones after
        lo = (b[i - 1] if i else 0) + 1
        b[i] = min(max(b[i], lo), frames - (n - 1 - i))
    return [b[0]] + [b[i] - b[i - 1] for i in range(1, n)]


def load_tts_module(ckpt, device):
    """The :class:`TTSFlowModule` of ``ckpt``, with its data metadata (a clear error otherwise)."""
    from tasks.tts.module import TTSFlowModule

    module = load_module(ckpt, device=device)
    if not isinstance(module, TTSFlowModule):
        raise ValueError(f"{ckpt} holds a {type(module).__name__}, not a tasks.tts.module.TTSFlowModule")
    if module.tts_meta is None:
        raise ValueError(f"{ckpt} has no TTS data metadata (the MelDataModule state in the checkpoint): it was not "
                         "written by gf fit with a MelDataModule")
    return module


def check_phones(module, phones: list[str], what: str, max_unknown: float = 0.2) -> list[int]:
    """Ids of ``phones``; refuses a phone set the checkpoint does not know (more than ``max_unknown`` unknown)."""
    vocab = module.vocab
    unknown = [p for p in phones if p not in vocab]
    if phones and len(unknown) > max_unknown * len(phones):
        raise ValueError(f"{what}: {len(unknown)} of {len(phones)} phones ({sorted(set(unknown))[:8]}...) are not in the "
                         "checkpoint's phone set; its phones do not come from the eSpeak NG English phonemizer that "
                         "--texts / gf sample use, so give the phones its training data used")
    return module.phone_ids(phones)


def _save_wav(path: Path, wav: torch.Tensor, sr: int, text: dict) -> None:
    from datamodules.audio import save_audio

    path.parent.mkdir(parents=True, exist_ok=True)
    save_audio(path, wav, sr)
    path.with_suffix(".txt").write_text(json.dumps(text, indent=1) + "\n")


def _plot_mels(path: Path, panels: list[tuple[str, np.ndarray]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 1.6 * len(panels)), squeeze=False)
    for ax, (title, m) in zip(axes[:, 0], panels):
        ax.imshow(m.T, origin="lower", aspect="auto", cmap="magma")
        ax.set_title(title, fontsize=8)
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_similarity(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # constant weights on a numeric axis; with a schedule (a string label) among them, one tick per row
    labels = [r["w"] for r in rows]
    numeric = all(isinstance(w, (int, float)) for w in labels)
    ws = labels if numeric else list(range(len(rows)))
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(ws, [r["sim_prompt"] for r in rows], "o-", label="generated vs its prompt")
    if all(r["sim_other"] is not None for r in rows):  # None: every scored utterance has the same voice
        ax.plot(ws, [r["sim_other"] for r in rows], "s--", label="generated vs another speaker's prompt")
    if not numeric:
        ax.set_xticks(ws, [str(w) for w in labels], rotation=20, fontsize=7)
    if rows and rows[0].get("sim_gt_prompt") is not None:
        ax.axhline(rows[0]["sim_gt_prompt"], color="k", lw=0.8, label="ground truth vs its prompt")
    if rows and rows[0].get("sim_gt_other") is not None:
        ax.axhline(rows[0]["sim_gt_other"], color="gray", lw=0.8, ls=":", label="ground truth vs another speaker")
    ax.set_xlabel("guidance weight w (1 = unguided)")
    ax.set_ylabel("cosine similarity of mel statistics")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass
class _Mode:
    """What the cells of one mode and prompt source share: the items, the left-out utterances, the mel panels and
    (once) the floor."""

    name: str
    items: list[EvalItem]
    skipped: list[str]
    others: dict[int, EvalItem | None]
    show: set[int]
    floor: dict | None = None
    panels: list = field(default_factory=list)
    source: str | None = None  # the prompt source of continuation ("same" or "other"); None in text-only


def _group(durations: str, source: str | None) -> str:
    """The name of a durations / prompt-source group in file names: "" for the default (predicted, same)."""
    parts = ([] if durations == "predicted" else [f"durations-{durations}"]) + \
        ([] if source in (None, "same") else [f"prompt-{source}"])
    return "_".join(parts)


def _comma_list(value: str, allowed: Sequence[str], option: str) -> list[str]:
    """A comma list of ``allowed`` values (deduplicated, in order); a clear error naming ``option`` otherwise."""
    got = list(dict.fromkeys(v.strip() for v in str(value).split(",") if v.strip()))
    bad = [v for v in got if v not in allowed]
    if bad or not got:
        raise ValueError(f"{option} must be a comma list of {', '.join(allowed)}; got {value!r}")
    return got


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def vocoder_identity(spec: str, vocoder) -> str:
    """A vocoder in a key: ``griffinlim:N_ITER``, or the SHA-256 of a TorchScript vocoder's file (not its path)."""
    from tasks.tts.vocoder import GriffinLimVocoder

    return f"griffinlim:{vocoder.n_iter}" if isinstance(vocoder, GriffinLimVocoder) else f"sha256:{file_sha256(spec)}"


class TTSTask(EvaluationTask):
    name = "tts"
    description = "Zero-shot TTS: WER vs guidance weight for continuation and text-only synthesis (tab:speech)."
    sample_description = ("Speak a text with a TTS checkpoint, optionally in the voice of an audio prompt (zero-shot): "
                          "a wav, its transcript file and its mel figure.")
    guidance_default = [1.0, 1.4, 1.8, 2.2, 2.6, 3.0]
    guidance_help = "; default 1,1.4,1.8,2.2,2.6,3"
    budgets = "nfe"
    batch_size_default = 8
    batch_size_help = "utterances per synthesis batch"
    starting_noise = "batch"  # drawn per batch of utterances (seeded by its first utterance), on the CPU
    columns = _SUMMARY_COLUMNS
    row_columns = [c for c in _SUMMARY_COLUMNS if c not in ("floor_raw", "n", "reused")]

    @classmethod
    def add_task_arguments(cls, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--mode", default="continuation", help="continuation, text-only, or both comma-separated")
        parser.add_argument("--prompt-seconds", type=float, default=3.0, help="continuation prompt length (default 3)")
        parser.add_argument("--manifest", default=None, help="manifest to take the test utterances from "
                                                             "(default: the checkpoint's)")
        parser.add_argument("--textgrid-dir", default=None, help="MFA TextGrids for a manifest without phones "
                                                                 "(default: the checkpoint's)")
        parser.add_argument("--split", default="test", help="manifest split to evaluate (default test: held-out "
                                                            "speakers and sentences)")
        parser.add_argument("--num-utterances", type=int, default=None, help="first N utterances (default all)")
        parser.add_argument("--texts", default=None, help="a file of sentences (one a line) to speak instead; "
                                                          "prompts come from the split's speakers")
        parser.add_argument("--vocoder", default="griffinlim", help="griffinlim[:N_ITER] or a TorchScript vocoder path")
        parser.add_argument("--duration-scale", type=float, default=1.0, help="multiply predicted durations")
        parser.add_argument("--asr-threads", type=int, default=1)
        parser.add_argument("--durations", default="predicted",
                            help="predicted (the duration model's), reference (the utterance's own aligned durations: "
                                 "the duration model's share of the WER), or both comma-separated (default predicted)")
        parser.add_argument("--prompt-source", default="same",
                            help="continuation: same (the utterance's own first seconds; the rest is spoken), other "
                                 "(the first seconds of the next utterance of the same speaker; the whole utterance "
                                 "is spoken: Voicebox's zero-shot setting), or both comma-separated (default same)")
        parser.add_argument("--first-words", type=int, default=3,
                            help="continuation: wer_first counts the errors on the first N reference words after the "
                                 "prompt, wer_rest on the others (default 3)")

    # ----------------------------------------------------------------------------------------------- evaluate
    def setup(self) -> None:
        self.modes = [m.strip() for m in self.args.mode.split(",") if m.strip()]
        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes:
            raise ValueError(f"--mode must be among {MODES}, got {self.args.mode!r}")
        args = self.args
        self.durations = _comma_list(getattr(args, "durations", "predicted"), DURATIONS, "--durations")
        self.sources = _comma_list(getattr(args, "prompt_source", "same"), PROMPT_SOURCES, "--prompt-source")
        self.first_words = int(getattr(args, "first_words", 3))
        if self.first_words < 1:
            raise ValueError(f"--first-words must be >= 1, got {self.first_words}")
        if "reference" in self.durations and float(args.duration_scale) != 1.0:
            raise ValueError(f"--duration-scale {args.duration_scale} scales the duration model's predictions, and "
                             "--durations reference uses none: evaluate reference durations at --duration-scale 1 "
                             "(a separate call from the scaled predicted ones)")
        if args.texts and "reference" in self.durations:
            raise ValueError("--durations reference synthesises with the utterances' own aligned durations, and "
                             "--texts sentences have no alignment: use --durations predicted with --texts")
        if args.texts and "other" in self.sources and "continuation" in self.modes:
            raise ValueError("--prompt-source other speaks a split utterance after another utterance's prompt; with "
                             "--texts every sentence already follows a prompt of another sentence: use "
                             "--prompt-source same with --texts")
        self.judge = None

    def load(self, ckpt):
        return load_tts_module(ckpt, self.device)

    def out_path(self, table: str | None = None) -> Path:
        return super().out_path(None if self.args.out and len(self.modes) == 1 else table)

    def cells(self):
        from datamodules.mel import read_manifest
        from tasks.tts.vocoder import load_vocoder

        args, module = self.args, self.module
        meta = module._meta()
        manifest = args.manifest or meta.get("manifest")
        if not manifest:
            raise ValueError(f"{self.ckpt} records no manifest; pass --manifest")
        textgrid_dir = args.textgrid_dir or meta.get("textgrid_dir")
        everything = read_manifest(manifest, textgrid_dir=textgrid_dir)
        heldout = set(meta.get("speakers_test") or []) if args.split == "test" else set()
        # the split's utterances; held-out speakers (the data module's heldout_speakers) are test speakers too
        utts = [u for u in everything if u.split == args.split or u.speaker in heldout]
        if not utts:
            raise ValueError(f"{manifest}: no utterances in split {args.split!r} (nor of the checkpoint's test speakers)")
        pool = utts  # --prompt-source other: prompts from the whole split, not only the first --num-utterances
        if args.num_utterances:
            utts = utts[: args.num_utterances]
        texts = None
        if args.texts:
            path = Path(args.texts)
            if not path.is_file():
                raise FileNotFoundError(f"--texts {args.texts}: no such file")
            texts = [line.strip() for line in path.read_text().splitlines() if line.strip()]
            if not texts:
                raise ValueError(f"--texts {args.texts}: no sentences")
        self.vocoder = load_vocoder(args.vocoder, module.frontend)
        vocoder_file = None if args.vocoder.lower().startswith("griffinlim") else str(args.vocoder)
        # the key holds what the rows are made of: the manifest's and a vocoder file's content (not their paths), the
        # TextGrids and the alignments read from them, the utterances
        fields = {"split": args.split, "manifest_sha256": file_sha256(manifest),
                  "textgrid_dir": None if textgrid_dir is None else str(textgrid_dir), "texts": data_digest(texts),
                  "vocoder": vocoder_identity(args.vocoder, self.vocoder), "duration_scale": args.duration_scale}
        hidden = {"utterances": [u.id for u in utts],
                  "alignments": data_digest([[u.id, u.phones, u.words] for u in utts])}
        self.state: dict[str, list[_Mode]] = {}
        for mode in self.modes:
            for source in (self.sources if mode == "continuation" else [None]):
                state = self._state(module, utts, pool, mode, source, texts)
                self.state.setdefault(mode, []).append(state)
                keyed = hidden if source != "other" else {  # the prompts come from the rest of the split too
                    **hidden, "prompt_alignments": data_digest([[u.id, u.phones, u.words] for u in pool])}
                for durations in self.durations:
                    mode_fields = {"mode": mode, **fields,
                                   "prompt_seconds": args.prompt_seconds if mode == "continuation" else None}
                    info = {"manifest": str(manifest), "vocoder_file": vocoder_file, "skipped": len(state.skipped)}
                    # the error split's settings: keyed away from their defaults, written always, so that rows made
                    # before they existed (predicted durations, the utterance's own prompt) still match
                    split = {"durations": durations}
                    if mode == "continuation":  # what the continuation rows and their analysis columns depend on
                        split.update(prompt_source=source, first_words=self.first_words)
                    for name, value in split.items():
                        (info if value == _SPLIT_DEFAULTS[name] else mode_fields)[name] = value
                    what = mode if mode == "text-only" else f"{mode} (prompt: {source})"
                    for spec in (s for sweep in self.sweeps() for s in sweep):
                        yield Cell([spec], mode_fields, keyed, info, table=mode, data=(state, durations),
                                   label=f"{what}, {durations} durations, {spec.describe()}: synthesis, vocoder, ASR")

    def _state(self, module, utts, pool, mode: str, source: str | None, texts) -> _Mode:
        """The items of one mode and prompt source, the other voice of each (similarity) and the utterances shown."""
        items, skipped = build_items(module, utts, mode, self.args.prompt_seconds, texts,
                                     reference_durations="reference" in self.durations and texts is None,
                                     prompt_source=source or "same", pool=pool)
        what = mode if source is None else f"{mode} with --prompt-source {source}"
        if not items:
            raise ValueError(f"no utterance can be evaluated in mode {what}: " + "; ".join(skipped[:3]))
        for reason in skipped:
            self.say(f"gf evaluate --task tts: {what}: left out {reason}")
        others = {}  # another speaker's prompt for every continuation item (the similarity baseline)
        if mode == "continuation":
            for it in items:
                cand = [o for o in items if o.voice != it.voice]
                others[it.index] = cand[it.index % len(cand)] if cand else None
        show = {it.index for it in items[: min(2, len(items))]}  # the utterances in the mel figure
        return _Mode(mode, items, skipped, others, show, source=source)

    def _floor(self, state: _Mode) -> dict:
        """The ground truth through the same vocoder and ASR (and the raw audio), its speaker similarities, for
        continuation the errors on the first words and the rest and the level jump at the prompt's end (of the
        utterance's own prompt only: with another utterance's prompt the ground truth has no such boundary), and the
        mel panels; on rank 0 (``{}`` elsewhere)."""
        from datamodules.audio import load_audio
        from tasks.tts.analysis import boundary_jump, split_error_rate
        from tasks.tts.asr import word_error_rate

        module, items, mode = self.module, state.items, state.name
        fe = module.frontend
        sr, hop = fe.sample_rate, fe.hop_length
        refs = [it.reference for it in items]
        local = []
        for k in self.progress(self.split(len(items)), desc=f"{mode}: ground truth through the vocoder and ASR",
                               unit="utt"):
            it = items[k]
            wav = load_audio(it.gt_audio, sr)
            mel = fe.mel(wav)
            voc = self.vocoder(mel)
            jump = boundary_jump(mel, it.gt_start_frame) if mode == "continuation" and state.source == "same" \
                else None
            local.append({"hyp_v": self.judge.transcribe(voc[it.gt_start_frame * hop:].numpy(), sr),
                          "hyp_r": self.judge.transcribe(wav[it.gt_start_frame * hop:].numpy(), sr),
                          "mel": mel if it.index in state.show else None, "jump": jump,
                          **self._similarities(state, it, module.normalize(mel[it.gt_start_frame:]))})
        gt = self.gather(local, len(items))
        if gt is None:
            return {}
        source = "" if state.source in (None, "same") else f", the whole utterance ({state.source} prompt)"
        state.panels += [(f"ground truth {it.index} ({it.speaker}{source}): {it.reference[:60]}", r["mel"].numpy())
                         for it, r in zip(items, gt) if r["mel"] is not None]
        floor = {"floor": word_error_rate(refs, [r["hyp_v"] for r in gt]),
                 "floor_raw": word_error_rate(refs, [r["hyp_r"] for r in gt]),
                 "sim_gt_prompt": _mean(r["sim_p"] for r in gt), "sim_gt_other": _mean(r["sim_o"] for r in gt)}
        if mode == "continuation":
            first, rest, _ = split_error_rate(refs, [r["hyp_v"] for r in gt], self.first_words)
            floor.update(floor_first=first, floor_rest=rest, floor_boundary_jump=_mean(r["jump"] for r in gt))
        return floor

    @staticmethod
    def _similarities(state: _Mode, it: EvalItem, mel: torch.Tensor) -> dict:
        """A continuation's speaker similarity to its own prompt and to another voice's (``None`` in text-only)."""
        from tasks.tts.similarity import speaker_similarity

        other = state.others.get(it.index) if state.name == "continuation" else None
        return {"sim_p": speaker_similarity(mel, it.prompt.mel) if state.name == "continuation" else None,
                "sim_o": speaker_similarity(mel, other.prompt.mel) if other is not None else None}

    def measure(self, cell: Cell) -> list[dict] | None:
        """One setting of one mode. Under ``torchrun`` the ground-truth utterances and the synthesis batches
        (synthesis, vocoder, ASR, similarity) are split across the ranks, round-robin, and gathered on rank 0, which
        computes WER and the means and writes every file; each batch's noise is seeded by its position, so the
        results equal one process's (the timings aside). ``durations="reference"`` synthesises with the items' own
        aligned durations (:func:`build_items`), so the model speaks at the ground truth's timing."""
        from tasks.tts.analysis import boundary_jump, split_error_rate
        from tasks.tts.asr import WhisperJudge, word_error_rate

        args, module, (state, durations), (spec,) = self.args, self.module, cell.data, cell.specs
        if self.judge is None:
            self.judge = WhisperJudge(cpu_threads=args.asr_threads)
        if state.floor is None:
            state.floor = self._floor(state) if all(it.gt_audio for it in state.items) else {}
        items, mode, bs = state.items, state.name, self.batch_size()
        fe = module.frontend
        sr, hop = fe.sample_rate, fe.hop_length
        out = self.out_path(mode)
        tag = spec.tag(guidance_only=len(self.specs()) == 1)
        group = _group(durations, state.source)
        folder = f"{group}_{tag}" if group else tag
        starts = list(range(0, len(items), bs))
        local = []
        for b in self.progress(self.split(len(starts)), desc=cell.label, unit="batch"):
            batch = items[starts[b]:starts[b] + bs]
            g = generator(eval_seed(args.seed, "tts", starts[b]))
            t0 = time.perf_counter()
            given = None
            if durations == "reference":
                given = [it.durations for it in batch]
                if any(d is None for d in given):
                    raise ValueError("--durations reference: an utterance has no reference durations (--texts?)")
            res = module.synthesize([check_phones(module, it.text_phones, f"utterance {it.index}") for it in batch],
                                    [it.prompt for it in batch], spec=spec, generator=g,
                                    duration_scale=args.duration_scale, durations=given)
            if self.model_device.type == "cuda":
                torch.cuda.synchronize()
            part = {"nfe": res.nfe, "synth_s": time.perf_counter() - t0, "voc_s": 0.0, "audio_s": 0.0, "utts": []}
            for it, mel, tp in zip(batch, res.mels, res.prompt_frames):
                mel = mel.float().cpu()
                t1 = time.perf_counter()
                wav = self.vocoder(module.denormalize(mel))
                part["voc_s"] += time.perf_counter() - t1
                part["audio_s"] += (mel.shape[0] - tp) * hop / sr
                log_mel = module.denormalize(mel)
                part["utts"].append({"wav": wav, "tp": tp, "hyp": self.judge.transcribe(wav[tp * hop:].numpy(), sr),
                                     "mel": log_mel if it.index in state.show else None,
                                     "jump": boundary_jump(log_mel, tp) if mode == "continuation" else None,
                                     **self._similarities(state, it, mel[tp:])})
            local.append(part)
        parts = self.gather(local, len(starts))
        if parts is None:  # not rank 0: its batches went to rank 0
            return None
        nfe = parts[-1]["nfe"]
        synth_s, voc_s, audio_s = (sum(p[k] for p in parts) for k in ("synth_s", "voc_s", "audio_s"))
        done = [u for p in parts for u in p["utts"]]
        refs, floor = [it.reference for it in items], state.floor
        hyps = [u["hyp"] for u in done]
        row = {"mode": mode, "w": spec.label, "wer": word_error_rate(refs, hyps),
               "floor": floor.get("floor"), "floor_raw": floor.get("floor_raw"), "n": len(items),
               "words": sum(len(r.split()) for r in refs), "nfe": nfe, "rtf": synth_s / max(audio_s, 1e-9),
               "rtf_vocoder": (synth_s + voc_s) / max(audio_s, 1e-9),
               "sim_prompt": _mean(u["sim_p"] for u in done), "sim_other": _mean(u["sim_o"] for u in done),
               "sim_gt_prompt": floor.get("sim_gt_prompt"), "sim_gt_other": floor.get("sim_gt_other")}
        per = [{} for _ in items]
        if mode == "continuation":  # where the error is: the first words after the prompt, the rest, the boundary
            first, rest, per = split_error_rate(refs, hyps, self.first_words)
            row.update(wer_first=first, wer_rest=rest, floor_first=floor.get("floor_first"),
                       floor_rest=floor.get("floor_rest"), boundary_jump=_mean(u["jump"] for u in done),
                       floor_boundary_jump=floor.get("floor_boundary_jump"))
        whole = state.source == "other"
        for it, u, errs in zip(items, done, per):
            extra = {**errs, "boundary_jump": u["jump"]} if mode == "continuation" else {}
            _save_wav(out.parent / f"{out.name}_audio" / folder / f"{it.index:04d}.wav", u["wav"], sr,
                      {"text": it.reference, "transcript": u["hyp"], "speaker": it.speaker, "mode": mode,
                       "utterance": it.utterance_id, "prompt": it.prompt_audio_id, "prompt_source": state.source,
                       "durations": durations, "scored_from_seconds": u["tp"] * hop / sr, "w": spec.label,
                       "nfe": nfe, "sampler": spec.fields(), **extra,
                       "note": ("the wav holds the prompt (of another utterance of the speaker: 'prompt') and the "
                                "whole utterance; ASR scored the audio after scored_from_seconds against 'text'"
                                if whole else "the wav holds the prompt and the continuation; ASR scored the audio "
                                "after scored_from_seconds against 'text'")})
            if u["mel"] is not None:
                state.panels.append((f"{folder} {it.index}: {u['hyp'][:70]}", u["mel"].numpy()))
        return [row]

    def finish(self, table, name) -> None:
        states, out = self.state[name], table.out
        if all(r["reused"] for r in table.rows):  # --resume reused every row: the figures are the run's that made them
            return
        _plot_mels(out.parent / f"{out.name}_mels.png", [p for state in states for p in state.panels])
        if name != "continuation":
            return
        groups: dict[str, list[dict]] = {}  # one similarity figure per durations / prompt source
        for r in table.rows:
            if r.get("sim_prompt") is not None:
                groups.setdefault(_group(r.get("durations", "predicted"), r.get("prompt_source")), []).append(r)
        for group, rows in groups.items():
            _plot_similarity(out.parent / f"{out.name}_similarity{'_' + group if group else ''}.png", rows)

    # ----------------------------------------------------------------------------------------------- gf sample
    @classmethod
    def add_sample_arguments(cls, parser: argparse.ArgumentParser) -> None:
        add_eval_arguments(parser, resume=False, out_help="output wav (default out.wav); the mel figure goes next to "
                                                          "it")
        add_sampler_arguments(parser, guidance_default=None, budgets="nfe",
                              guidance_help="; one weight or schedule (default: the checkpoint's sampling.guidance)")
        parser.add_argument("--text", required=True, help="what to say")
        parser.add_argument("--prompt", default=None, help="a wav of the voice to continue (zero-shot)")
        parser.add_argument("--prompt-text", default=None, help="the prompt's transcript (needed with --prompt)")
        parser.add_argument("--vocoder", default="griffinlim", help="griffinlim[:N_ITER] or a TorchScript vocoder path")
        parser.add_argument("--duration-scale", type=float, default=1.0, help="multiply predicted durations")
        parser.set_defaults(out="out.wav")

    def sample(self, args: argparse.Namespace) -> dict:
        from datamodules.audio import load_audio
        from tasks.tts.espeak import phonemize
        from tasks.tts.module import Prompt
        from tasks.tts.vocoder import load_vocoder

        ctx = current()
        if not ctx.is_main:  # one utterance: nothing to split; under torchrun rank 0 makes it, the others write nothing
            return {}
        ckpt = resolve_checkpoint(args.ckpt)
        module = load_tts_module(ckpt, ctx.resolve_device(args.device))
        specs = sampling_specs(args, module)
        if len(specs) != 1 or (args.guidance and len(args.guidance) != 1):
            raise ValueError("gf sample --task tts makes one utterance with one setting: give one value each of "
                             "--guidance, --solver, --nfe, --temperature, --time-grid (gf evaluate --task tts sweeps them)")
        spec = specs[0] if not args.guidance else specs[0].replace(guidance=args.guidance[0])
        fe = module.frontend
        vocoder = load_vocoder(args.vocoder, fe)
        prompt = None
        if args.prompt is not None:
            if not args.prompt_text:
                raise ValueError("--prompt needs --prompt-text (the prompt's transcript, to align its phones)")
            mel = fe.mel(load_audio(args.prompt, fe.sample_rate))
            phones = check_phones(module, phonemize(args.prompt_text), "--prompt-text")
            dur = prompt_durations(module.predict_durations([phones])[0], mel.shape[0])
            if dur is None:
                raise ValueError(f"--prompt {args.prompt}: {mel.shape[0]} frames are too few for the "
                                 f"{len(phones)} phones of --prompt-text")
            prompt = Prompt(mel=module.normalize(mel), phone_ids=phones, durations=dur)
        g = generator(eval_seed(args.seed, "tts", 0))
        t0 = time.perf_counter()
        res = module.synthesize([check_phones(module, phonemize(args.text), "--text")], [prompt], spec=spec,
                                generator=g, duration_scale=args.duration_scale)
        synth = time.perf_counter() - t0
        mel = module.denormalize(res.mels[0].float().cpu())
        wav = vocoder(mel)[res.prompt_frames[0] * fe.hop_length:]
        out = Path(args.out)
        _save_wav(out, wav, fe.sample_rate, {"text": args.text, "prompt": args.prompt, "w": spec.label,
                                             "nfe": res.nfe, "sampler": spec.fields()})
        _plot_mels(out.with_suffix(".png"), [(args.text[:80], mel.numpy())])
        summary = {"wav": str(out), "seconds": round(len(wav) / fe.sample_rate, 3), "nfe": res.nfe,
                   "synthesis_s": round(synth, 3), "checkpoint": str(ckpt), **spec.fields()}
        print(json.dumps(summary))
        return summary
