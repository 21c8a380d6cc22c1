#!/usr/bin/env bash
# The speech results (results/README.md "Zero-shot TTS"), on the eSpeak NG corpus made here, with the CPU config.
#   bash tools/tts_results.sh data      # tools/make_tts_corpus.py -> data/tts/espeak (~2 min)
#   bash tools/tts_results.sh train     # gf fit -c configs/tts/espeak_cpu.yaml (<= 58 min on 2 cores)
#   bash tools/tts_results.sh wer       # WER vs w for continuation and text-only (tab:speech), with the floor,
#                                       # RTF and speaker similarity -> results/tts/{continuation,text-only}.*
#   bash tools/tts_results.sh short     # continuation with a 1.5 s prompt (a share of the utterance that training
#                                       # saw: its context is at most 30% of a <= 4 s crop) -> results/tts/continuation_p1.5.*
#   bash tools/tts_results.sh sample    # results/tts/sample.wav for a person to listen to
# N (default: all 120 test utterances) limits the utterances per mode.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
GF=.venv/bin/gf
PY=.venv/bin/python
RUN=runs/tts/espeak_cpu
NARG=$([ -n "${N:-}" ] && echo "--num-utterances $N" || echo "")
case "${1:-wer}" in
  data)
    $PY tools/make_tts_corpus.py --out data/tts/espeak --seed 0
    ;;
  train)
    $GF fit -c configs/tts/espeak_cpu.yaml --trainer.default_root_dir "$RUN"
    ;;
  wer)
    for mode in continuation text-only; do
      $GF evaluate --task tts --ckpt "$RUN" --mode "$mode" --prompt-seconds 3 \
        --guidance 1.0,1.4,1.8,2.2,2.6,3.0 --nfe 32 --solver midpoint $NARG --out "results/tts/$mode"
    done
    ;;
  short)
    $GF evaluate --task tts --ckpt "$RUN" --mode continuation --prompt-seconds 1.5 \
      --guidance 1.0,1.8,3.0 --nfe 32 --solver midpoint $NARG --out results/tts/continuation_p1.5
    ;;
  sample)
    $GF sample --task tts --ckpt "$RUN" --text "Flow matching with guidance speaks more clearly." \
      --guidance 2.0 --nfe 32 --out results/tts/sample.wav
    ;;
  *)
    echo "usage: bash tools/tts_results.sh data|train|wer|short|sample" >&2; exit 2
    ;;
esac
