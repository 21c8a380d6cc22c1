"""``gf evaluate --task tts``: WER of zero-shot TTS against the guidance weight (``tab:speech``), and ``gf sample``.

For each guidance weight ``w`` (``w = 1``: unguided) and mode it synthesises held-out sentences of held-out speakers
(the ``test`` split of the checkpoint's manifest, or ``--texts``), vocodes them, transcribes them with the ASR judge
(Whisper tiny.en, :mod:`tasks.tts.asr`) and reports the corpus word error rate:

* ``continuation``: the prompt is the first ``--prompt-seconds`` of the utterance, cut at the last word boundary
  before it; the model speaks the rest of the text. Only the continuation (after the prompt) is transcribed and
  scored, against the words after the cut.
* ``text-only``: no prompt; the whole text is spoken (durations from the duration model in both modes).

Every row carries the **floor**: the same utterances' ground-truth mels through the same vocoder and ASR (and
``floor_raw``: the ground-truth audio with no vocoder). Also per row: NFE, the real-time factor (synthesis seconds
/ generated audio seconds) without and with the vocoder, and, for continuation, the speaker similarity of the
generated continuation to its own prompt versus another held-out speaker's prompt (:mod:`tasks.tts.similarity`),
with the ground truth's as reference. Results per mode (default ``--out``: ``RUN/eval/tts``): a
:class:`gf.evaluation.ResultTable` ``{out}_{mode}.csv``/``.json`` written after every weight (``--resume``), every
utterance as ``{out}_{mode}_audio/{setting}/{i:04d}.wav`` with ``.txt`` (text, reference, transcript),
``{out}_{mode}_mels.png`` and, for continuation, ``{out}_{mode}_similarity.png``. Progress bars follow the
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gf.distributed import current, gather_ordered, split_indices
from gf.evaluation import (ResultTable, add_eval_arguments, add_sampler_arguments, default_out, progress, provenance,
                           sampling_specs)
from gf.evaluation.provenance import data_digest
from gf.evaluation.spec import noise_fields
from gf.results import format_table
from gf.sampling import load_module, resolve_checkpoint
from gf.seeds import eval_seed, generator
from gf.tasks import Task

__all__ = ["TTSTask", "EvalItem", "build_items", "prompt_cut"]

MODES = ("continuation", "text-only")
#: the columns a finished evaluation prints (one row per mode x setting)
_SUMMARY_COLUMNS = ["mode", "w", "solver", "nfe", "time_grid", "temperature", "wer", "floor", "floor_raw", "n", "rtf",
                    "rtf_vocoder", "sim_prompt", "sim_other", "reused"]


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


def build_items(module, utts: list, mode: str, prompt_seconds: float, texts: list[str] | None = None,
                phonemize=None) -> tuple[list[EvalItem], list[str]]:
    """The evaluation items of ``mode`` and the reasons utterances were left out (reported, never silent)."""
    from tasks.tts.module import Prompt

    fe = module.frontend
    items, skipped = [], []
    if texts is not None and phonemize is None:
        from tasks.tts.espeak import phonemize
    n = len(texts) if texts is not None else len(utts)
    for i in range(n):
        utt = utts[i % len(utts)]
        if mode == "text-only":
            if texts is not None:
                items.append(EvalItem(i, utt.speaker, texts[i], phonemize(texts[i])))
            else:
                items.append(EvalItem(i, utt.speaker, utt.text, [p for p, _, _ in utt.phones], gt_audio=utt.audio))
            continue
        if not utt.words:
            skipped.append(f"{utt.id}: no word alignment (continuation needs 'words' in the manifest)")
            continue
        k = prompt_cut(utt.words, prompt_seconds)
        if k == 0 or (texts is None and k >= len(utt.words)):
            skipped.append(f"{utt.id}: no word boundary leaves both a prompt <= {prompt_seconds} s and words after it")
            continue
        cut_s = utt.words[k - 1][2]
        mel, dur = _frames_of(utt, fe)
        bounds = np.cumsum([0] + dur)
        # the first phone that starts at or after the word boundary: eSpeak's word events (and so word
        # boundaries) come up to ~60 ms before the word's first phone, so the nearest boundary can be one phone early
        j = next((i for i, (_, start, _) in enumerate(utt.phones) if start >= cut_s - 1e-4), len(utt.phones))
        if j == 0 or j >= len(dur) or bounds[j] == 0:
            skipped.append(f"{utt.id}: the prompt cut at {cut_s:.2f} s is not inside the phone alignment")
            continue
        tp = int(bounds[j])
        ids = module.phone_ids([p for p, _, _ in utt.phones[:j]])
        prompt = Prompt(mel=module.normalize(mel[:tp]), phone_ids=ids, durations=dur[:j])
        if texts is not None:
            items.append(EvalItem(i, utt.speaker, texts[i], phonemize(texts[i]), prompt, utt.id))
        else:
            rest = " ".join(w for w, _, _ in utt.words[k:])
            items.append(EvalItem(i, utt.speaker, rest, [p for p, _, _ in utt.phones[j:]], prompt, utt.id,
                                  gt_audio=utt.audio, gt_start_frame=tp))
    voices = {u.speaker: str(u.extra.get("voice", u.speaker)) for u in utts}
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


def _setting_tag(spec, several: bool) -> str:
    """A folder name for one setting's wavs: ``w2.2`` when only the guidance varies, else ``sde8_T0.5_w2.2``
    (``euler16_sway-1_w2`` on a sway grid);
    no ':' (a schedule's spec ``interval:2:0.2:0.8`` becomes ``winterval_2_0.2_0.8``)."""
    label = spec.label
    w = label.replace(":", "_") if isinstance(label, str) else f"{label:g}"
    if not several:
        return f"w{w}"
    parts = [f"{spec.solver}{spec.steps if spec.steps is not None else ''}"]
    if spec.fields()["temperature"] is not None:
        parts.append(f"T{spec.temperature:g}")
    if spec.fields()["sde_diffusion"] is not None:
        parts.append(spec.sde_diffusion)
    if spec.fields().get("time_grid") is not None:
        parts.append(spec.time_grid.replace(":", ""))
    return "_".join(parts + [f"w{w}"])


class TTSTask(Task):
    name = "tts"
    description = "Zero-shot TTS: WER vs guidance weight for continuation and text-only synthesis (tab:speech)."
    sample_description = ("Speak a text with a TTS checkpoint, optionally in the voice of an audio prompt (zero-shot): "
                          "a wav, its transcript file and its mel figure.")

    @classmethod
    def add_arguments(cls, parser: argparse.ArgumentParser) -> None:
        add_eval_arguments(parser)
        add_sampler_arguments(parser, guidance_default=[1.0, 1.4, 1.8, 2.2, 2.6, 3.0], budgets="nfe",
                              guidance_help="; default 1,1.4,1.8,2.2,2.6,3")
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
        parser.add_argument("--batch-size", type=int, default=8, help="utterances per synthesis batch (default 8)")
        parser.add_argument("--duration-scale", type=float, default=1.0, help="multiply predicted durations")
        parser.add_argument("--asr-threads", type=int, default=1)

    # ----------------------------------------------------------------------------------------------- evaluate
    def run(self, args: argparse.Namespace) -> list[dict]:
        from datamodules.mel import read_manifest
        from tasks.tts.asr import WhisperJudge
        from tasks.tts.vocoder import load_vocoder

        modes = [m.strip() for m in args.mode.split(",") if m.strip()]
        bad = [m for m in modes if m not in MODES]
        if bad or not modes:
            raise ValueError(f"--mode must be among {MODES}, got {args.mode!r}")
        ckpt = resolve_checkpoint(args.ckpt)
        module = load_tts_module(ckpt, current().resolve_device(args.device))
        specs = sampling_specs(args, module, announce=current().is_main)
        meta = module._meta()
        manifest = args.manifest or meta.get("manifest")
        if not manifest:
            raise ValueError(f"{ckpt} records no manifest; pass --manifest")
        everything = read_manifest(manifest, textgrid_dir=args.textgrid_dir or meta.get("textgrid_dir"))
        heldout = set(meta.get("speakers_test") or []) if args.split == "test" else set()
        # the split's utterances; held-out speakers (the data module's heldout_speakers) are test speakers too
        utts = [u for u in everything if u.split == args.split or u.speaker in heldout]
        if not utts:
            raise ValueError(f"{manifest}: no utterances in split {args.split!r} (nor of the checkpoint's test speakers)")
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
        vocoder = load_vocoder(args.vocoder, module.frontend)
        judge = WhisperJudge(cpu_threads=args.asr_threads)
        prov = provenance(module, ckpt)
        base_out = default_out(ckpt, "tts", args.out)
        all_rows = []
        for mode in modes:
            out = base_out if args.out and len(modes) == 1 else base_out.with_name(f"{base_out.name}_{mode}")
            cell = {"task": "tts", "mode": mode, "prompt_seconds": args.prompt_seconds if mode == "continuation" else
                    None, "split": args.split, "manifest": str(manifest), "utterances": [u.id for u in utts],
                    "texts": data_digest(texts), "vocoder": args.vocoder, "duration_scale": args.duration_scale,
                    "batch_size": args.batch_size}
            all_rows += self._evaluate_mode(module, ckpt, prov, utts, texts, mode, args, specs, vocoder, judge, out,
                                            cell)
        return all_rows

    def _floor(self, module, items, mode, others, show, vocoder, judge, no_progress: bool) -> dict:
        """The ground truth through the same vocoder and ASR (and the raw audio), its speaker similarities and the
        mel panels; on rank 0 (``{}`` elsewhere)."""
        from datamodules.audio import load_audio
        from tasks.tts.asr import word_error_rate
        from tasks.tts.similarity import speaker_similarity

        ctx = current()
        fe = module.frontend
        sr, hop = fe.sample_rate, fe.hop_length
        refs = [it.reference for it in items]
        local = []
        mine = split_indices(len(items), ctx)
        for k in progress(mine, desc=f"{mode}: ground truth through the vocoder and ASR", unit="utt",
                          enabled=not no_progress):
            it = items[k]
            wav = load_audio(it.gt_audio, sr)
            mel = fe.mel(wav)
            voc = vocoder(mel)
            rec = {"hyp_v": judge.transcribe(voc[it.gt_start_frame * hop:].numpy(), sr),
                   "hyp_r": judge.transcribe(wav[it.gt_start_frame * hop:].numpy(), sr),
                   "mel": mel if it.index in show else None, "own": None, "other": None}
            if mode == "continuation":
                g = module.normalize(mel[it.gt_start_frame:])
                rec["own"] = speaker_similarity(g, it.prompt.mel)
                if others[it.index] is not None:
                    rec["other"] = speaker_similarity(g, others[it.index].prompt.mel)
            local.append(rec)
        gt = gather_ordered(local, len(items), ctx)
        if gt is None:
            return {}
        out = {"floor": word_error_rate(refs, [r["hyp_v"] for r in gt]),
               "floor_raw": word_error_rate(refs, [r["hyp_r"] for r in gt]), "sim_gt_prompt": None,
               "sim_gt_other": None,
               "panels": [(f"ground truth {it.index} ({it.speaker}): {it.reference[:60]}", r["mel"].numpy())
                          for it, r in zip(items, gt) if r["mel"] is not None]}
        if mode == "continuation":
            oth = [r["other"] for r in gt if r["other"] is not None]
            out["sim_gt_prompt"] = float(np.mean([r["own"] for r in gt]))
            out["sim_gt_other"] = float(np.mean(oth)) if oth else None
        return out

    def _evaluate_mode(self, module, ckpt, prov, utts, texts, mode, args, specs, vocoder, judge, out: Path,
                       cell: dict) -> list[dict]:
        """One mode's rows. Under ``torchrun`` the ground-truth utterances and, for every setting, the synthesis
        batches (synthesis, vocoder, ASR, similarity) are split across the ranks, round-robin, and gathered on
        rank 0, which computes WER and the means and writes every file; each batch's noise is seeded by its
        position, so the results equal one process's (the timings aside)."""
        from tasks.tts.asr import word_error_rate
        from tasks.tts.similarity import speaker_similarity

        ctx = current()
        fe = module.frontend
        sr, hop = fe.sample_rate, fe.hop_length
        items, skipped = build_items(module, utts, mode, args.prompt_seconds, texts)
        if not items:
            raise ValueError(f"no utterance can be evaluated in mode {mode!r}: " + "; ".join(skipped[:3]))
        if ctx.is_main:
            for s in skipped:
                print(f"gf evaluate --task tts: left out {s}")
        refs = [it.reference for it in items]
        show = {it.index for it in items[: min(2, len(items))]}  # the utterances in the mel figure
        # another speaker's prompt for every continuation item (the similarity baseline)
        others = {}
        if mode == "continuation":
            for it in items:
                cand = [o for o in items if o.voice != it.voice]
                others[it.index] = cand[it.index % len(cand)] if cand else None
        table = ResultTable(out, resume=args.resume, ctx=ctx)
        settings = [base.replace(guidance=w) for base in specs for w in args.guidance]
        device = next(module.parameters()).device
        keys = [table.key(prov, spec, **{**cell, **noise_fields([spec], args.batch_size, device)})  # cell has the
                for spec in settings]                                                       # batch size already
        todo = []
        for spec, key in zip(settings, keys):
            reused = table.lookup(key)
            if reused is not None:
                table.add_reused([reused])
            else:
                todo.append((spec, key))
        if not todo:  # every cell was computed before (--resume): show them, as a run that computes them does
            print(format_table(table.rows, _SUMMARY_COLUMNS))
            return table.rows
        floor = {}
        if all(it.gt_audio for it in items):
            floor = self._floor(module, items, mode, others, show, vocoder, judge, args.no_progress)
        panels: list[tuple[str, np.ndarray]] = list(floor.get("panels", []))
        starts = list(range(0, len(items), args.batch_size))
        for spec, key in todo:
            tag = _setting_tag(spec, several=len(specs) > 1)
            local = []
            mine = split_indices(len(starts), ctx)
            for b in progress(mine, desc=f"{mode} {spec.describe()}: synthesis, vocoder, ASR", unit="batch",
                              enabled=not args.no_progress):
                start = starts[b]
                batch = items[start:start + args.batch_size]
                g = generator(eval_seed(args.seed, "tts", start))
                t0 = time.perf_counter()
                res = module.synthesize([check_phones(module, it.text_phones, f"utterance {it.index}") for it in batch],
                                        [it.prompt for it in batch], spec=spec, generator=g,
                                        duration_scale=args.duration_scale)
                if torch.cuda.is_available() and next(module.parameters()).is_cuda:
                    torch.cuda.synchronize()
                part = {"nfe": res.nfe, "synth_s": time.perf_counter() - t0, "voc_s": 0.0, "audio_s": 0.0, "utts": []}
                for it, mel, tp in zip(batch, res.mels, res.prompt_frames):
                    mel = mel.float().cpu()
                    t1 = time.perf_counter()
                    wav = vocoder(module.denormalize(mel))
                    part["voc_s"] += time.perf_counter() - t1
                    part["audio_s"] += (mel.shape[0] - tp) * hop / sr
                    u = {"wav": wav, "tp": tp, "hyp": judge.transcribe(wav[tp * hop:].numpy(), sr),
                         "sim_p": None, "sim_o": None, "mel": module.denormalize(mel) if it.index in show else None}
                    if mode == "continuation":
                        gen = mel[tp:]
                        u["sim_p"] = speaker_similarity(gen, it.prompt.mel)
                        if others[it.index] is not None:
                            u["sim_o"] = speaker_similarity(gen, others[it.index].prompt.mel)
                    part["utts"].append(u)
                local.append(part)
            parts = gather_ordered(local, len(starts), ctx)
            if parts is None:  # not rank 0: its batches went to rank 0
                continue
            nfe = parts[-1]["nfe"]
            synth_s = sum(p["synth_s"] for p in parts)
            voc_s = sum(p["voc_s"] for p in parts)
            audio_s = sum(p["audio_s"] for p in parts)
            done = [u for p in parts for u in p["utts"]]
            hyps = [u["hyp"] for u in done]
            sims_p = [u["sim_p"] for u in done if u["sim_p"] is not None]
            sims_o = [u["sim_o"] for u in done if u["sim_o"] is not None]
            for it, u in zip(items, done):
                tp = u["tp"]
                _save_wav(out.parent / f"{out.name}_audio" / tag / f"{it.index:04d}.wav", u["wav"], sr,
                          {"text": it.reference, "transcript": u["hyp"], "speaker": it.speaker, "mode": mode,
                           "prompt": it.prompt_audio_id, "scored_from_seconds": tp * hop / sr, "w": spec.label,
                           "nfe": nfe, "sampler": spec.fields(),
                           "note": "the wav holds the prompt and the continuation; ASR scored the audio "
                                   "after scored_from_seconds against 'text'"})
                if u["mel"] is not None:
                    panels.append((f"{tag} {it.index}: {u['hyp'][:70]}", u["mel"].numpy()))
            row = {
                "mode": mode, "w": spec.label, "wer": word_error_rate(refs, hyps), "floor": floor.get("floor"),
                "floor_raw": floor.get("floor_raw"), "n": len(items), "words": sum(len(r.split()) for r in refs),
                "nfe": nfe, **spec.fields(), "rtf": synth_s / max(audio_s, 1e-9),
                "rtf_vocoder": (synth_s + voc_s) / max(audio_s, 1e-9),
                "sim_prompt": float(np.mean(sims_p)) if sims_p else None,
                "sim_other": float(np.mean(sims_o)) if sims_o else None,
                "sim_gt_prompt": floor.get("sim_gt_prompt"), "sim_gt_other": floor.get("sim_gt_other"),
                **{k: v for k, v in cell.items() if k != "utterances"}, "skipped": len(skipped), **prov,
                "device": str(next(module.parameters()).device),
            }
            table.add(row, key=key)
            print(format_table([row], ["mode", "w", "solver", "nfe", "time_grid", "temperature", "wer", "floor", "rtf",
                                       "rtf_vocoder", "sim_prompt", "sim_other"]), flush=True)
        if not ctx.is_main:
            return table.rows
        _plot_mels(out.parent / f"{out.name}_mels.png", panels)
        rows = table.rows
        if mode == "continuation" and rows and rows[0].get("sim_prompt") is not None:
            _plot_similarity(out.parent / f"{out.name}_similarity.png", [r for r in rows if r.get("sim_prompt")
                                                                          is not None])
        print(format_table(rows, _SUMMARY_COLUMNS))
        return rows

    # ----------------------------------------------------------------------------------------------- gf sample
    @classmethod
    def add_sample_arguments(cls, parser: argparse.ArgumentParser) -> None:
        add_eval_arguments(parser, resume=False, out_help="output wav (default out.wav); the mel figure goes next to "
                                                          "it")
        add_sampler_arguments(parser, guidance_default=None, budgets="nfe",
                              guidance_help="; one weight or schedule (default: the checkpoint's sample_guidance)")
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
