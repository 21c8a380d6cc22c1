"""Real-time factor of TTS synthesis on CPU: today's evaluation path against the fast path, side by side.

RTF = (synthesis seconds [+ vocoder seconds]) / seconds of audio made; synthesis counts the duration model and the
guided flow. Every variant speaks the same held-out test sentences (text-only, durations from the duration model, so
every variant makes the same amount of audio) with the same checkpoint, interleaved (A, B, C, ... per round; the upper
median over the rounds after a warm-up round). Variants (``--variants``, in this order by default):

* ``before``: the first recipe's evaluation path: midpoint, 16 steps (NFE 32), w = 2, fp32, Griffin-Lim 64 iterations.
* ``nfe16``: euler, 16 steps (NFE 16) on the sway grid, w = 2, fp32, Griffin-Lim 64.
* ``nfe16_bf16``: as ``nfe16`` with the net under bf16 autocast (only where the CPU has bf16 natively).
* ``nfe16_bf16_gl32``: as ``nfe16_bf16`` with 32 Griffin-Lim iterations.
* ``nfe16_bf16_gl32_interval``: as ``nfe16_bf16_gl32`` with the guidance interval ``interval:2:0:0.5`` (w = 2 on
  t <= 0.5, unguided after it, where the null forward is skipped).
* ``nfe16_bf16_gl32_batchgl``: as ``nfe16_bf16_gl32`` with Griffin-Lim run once on the padded batch.

    python bench/tts_rtf.py --ckpt runs/tts/espeak_cpu [--utterances 8] [--rounds 2] [--threads 2]

Writes ``bench/results/tts_rtf.{csv,json}`` (``--out``) and the machine next to it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from bench.common import RESULTS, machine, set_threads, write_results  # noqa: E402
from bench.timing import interleaved_clocks  # noqa: E402

#: name -> (solver, steps, time grid, guidance, precision, Griffin-Lim iterations, batched Griffin-Lim)
VARIANTS = {
    "before": ("midpoint", 16, "uniform", 2.0, "32", 64, False),
    "nfe16": ("euler", 16, "sway:-1", 2.0, "32", 64, False),
    "nfe16_bf16": ("euler", 16, "sway:-1", 2.0, "bf16", 64, False),
    "nfe16_bf16_gl32": ("euler", 16, "sway:-1", 2.0, "bf16", 32, False),
    "nfe16_bf16_gl32_interval": ("euler", 16, "sway:-1", "interval:2:0:0.5", "bf16", 32, False),
    "nfe16_bf16_gl32_batchgl": ("euler", 16, "sway:-1", 2.0, "bf16", 32, True),
}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True,
                   help="a TTS run folder or checkpoint (gf fit -c configs/tts/espeak_cpu.yaml)")
    p.add_argument("--utterances", type=int, default=8, help="test utterances, one synthesis batch (default 8)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--out", default=str(RESULTS / "tts_rtf"))
    args = p.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        raise SystemExit(f"--variants: unknown {bad}; known: {', '.join(VARIANTS)}")
    set_threads(args.threads)

    from datamodules.mel import read_manifest
    from gf.precision import native_bf16
    from gf.evaluation.sweep import resolve_checkpoint
    from gf.seeds import generator
    from tasks.tts.evaluate import build_items, load_tts_module
    from tasks.tts.vocoder import GriffinLimVocoder

    ckpt = resolve_checkpoint(args.ckpt)
    module = load_tts_module(ckpt, "cpu")
    module.eval()
    utts = [u for u in read_manifest(module._meta()["manifest"]) if u.split == "test"][: args.utterances]
    items, _ = build_items(module, utts, "text-only", 3.0)
    ids = [module.phone_ids(it.text_phones) for it in items]
    fe = module.frontend
    if not native_bf16("cpu"):
        names = [n for n in names if VARIANTS[n][4] != "bf16"]
        print("tts_rtf: this CPU has no native bf16: the bf16 variants are left out", file=sys.stderr)
    vocoders = {n: GriffinLimVocoder(fe, n_iter=VARIANTS[n][5]) for n in names}
    clocks = {n: {"synth": [], "voc": [], "audio": 0.0, "nfe": 0} for n in names}

    def run(name):
        solver, steps, grid, w, precision, _, batched = VARIANTS[name]
        spec = module.resolve_spec(None, solver=solver, steps=steps, guidance=w, precision=precision).replace(
            time_grid=grid)
        t0 = time.perf_counter()
        out = module.synthesize(ids, spec=spec, generator=generator(0))
        t1 = time.perf_counter()
        mels = [module.denormalize(m.float()) for m in out.mels]
        v = vocoders[name]
        wavs = v.batch(mels) if batched else [v(m) for m in mels]
        t2 = time.perf_counter()
        c = clocks[name]
        c["synth"].append(t1 - t0)
        c["voc"].append(t2 - t1)
        c["audio"] = sum(w.shape[0] for w in wavs) / fe.sample_rate
        c["nfe"] = out.nfe

    interleaved_clocks({n: (lambda n=n: run(n)) for n in names}, repeats=args.rounds, warmup=1)
    rows = []
    base = None
    for n in names:
        c = clocks[n]
        synth = sorted(c["synth"][1:])[len(c["synth"][1:]) // 2]  # the rounds after warm-up: their upper median
        voc = sorted(c["voc"][1:])[len(c["voc"][1:]) // 2]
        solver, steps, grid, w, precision, gl, batched = VARIANTS[n]
        row = {"variant": n, "solver": solver, "nfe": c["nfe"], "time_grid": grid, "guidance": w,
               "precision": precision, "griffin_lim_iters": gl, "batched_gl": batched, "utterances": len(ids),
               "audio_s": c["audio"], "synth_s": synth, "vocoder_s": voc, "rtf": synth / c["audio"],
               "rtf_vocoder": (synth + voc) / c["audio"]}
        base = base or row
        row["speedup_vs_first"] = base["rtf_vocoder"] / row["rtf_vocoder"]
        rows.append(row)
    meta = {**machine(args.threads), "checkpoint": str(ckpt), "rounds": args.rounds,
            "note": "RTF = seconds / seconds of audio made; the upper median over the rounds after one warm-up round"}
    write_results(rows, args.out, meta, columns=["variant", "nfe", "precision", "griffin_lim_iters", "batched_gl",
                                                 "guidance", "audio_s", "synth_s", "vocoder_s", "rtf",
                                                 "rtf_vocoder", "speedup_vs_first"])


if __name__ == "__main__":
    main()
