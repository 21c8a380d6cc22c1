#!/usr/bin/env bash
# The speech results (results/README.md "Zero-shot TTS"), on the eSpeak NG corpus made here, with the CPU recipe.
#   bash tools/tts_results.sh data      # tools/make_tts_corpus.py -> data/tts/espeak (~2 min)
#   bash tools/tts_results.sh train     # gf fit -c configs/tts/espeak_cpu.yaml (2,500 steps, 77 min in fp32 on 2 cores)
#   bash tools/tts_results.sh steps     # every saved checkpoint on 40 validation utterances -> results/tts/val/*_steps*
#   bash tools/tts_results.sh curve     # val/wer of the WER callback (and `steps`) vs step -> results/tts/learning_curve.*
#   bash tools/tts_results.sh tune      # the inference levers on the validation split (training speakers, held-out
#                                       # sentences; never the test utterances) -> results/tts/val/*: w, time grid
#                                       # and NFE, samplers, guidance interval, Griffin-Lim iterations
#   bash tools/tts_results.sh tune_w    # only tune's first sweeps, the guidance weight per mode for Euler and for the
#                                       # recipe's ancestral T = 0.5 -> results/tts/val/*_w, *_ancestral_w
#   bash tools/tts_results.sh tune_noise  # the source's std for Euler (NOISES), the ancestral T (TEMPS), w = 2, on
#                                       # validation -> results/tts/val/*_noise
#   bash tools/tts_results.sh wer       # the test set (120 utterances of held-out speakers): unguided, at the w chosen
#                                       # on validation (gf select on tune_w's tables), and the ancestral sampler at
#                                       # its w chosen there -> results/tts/espeak_cpu_*
#   bash tools/tts_results.sh select    # wer's choices with their validation and test WER -> results/tts/selected.*
#   bash tools/tts_results.sh ablate    # the training levers one at a time at STEPS (default 2,500) steps (each run a
#                                       # whole warmup + cosine schedule), LEVERS (default: the measured ones) one
#                                       # after the other (SIDE=1: side by side, one thread each) -> runs/tts/ablate_<lever>
#   bash tools/tts_results.sh ablate_wer  # each ablation run, w = 2, NFE 16 on the sway grid: validation (40
#                                       # utterances, euler) and test (text-only: euler and ancestral T = 0.5;
#                                       # continuation: CONT_SOLVERS, default euler,ancestral) -> results/tts/ablation/
#   bash tools/tts_results.sh ablate_table  # each run's learning curve and the lever table (tools/tts_ablation_table.py)
#                                       # -> results/tts/ablation/{curve_<lever>,table}.*
#   LEVERS="text_encoder phone_position prior prior_source split_dropout conditioning regressor" \
#     bash tools/tts_results.sh ablate  # issue 37's conditioning levers (text_encoder
#                                       # phone_position prior prior_source split_dropout conditioning) and the regressor
#                                       # (configs/tts/espeak_regressor_cpu.yaml); then ablate_wer / ablate_table as above
#   LEVERS="recipe prior_source prior ..." TABLE=conditioning bash tools/tts_results.sh ablate_wer / ablate_table
#                                       # the conditioning levers against the recipe's own run ($RUN, lever "recipe")
#                                       # -> results/tts/ablation/conditioning.{md,csv,json}
#   bash tools/tts_results.sh parts_w   # w_text x w_prompt (parts:text=W:prompt=W) of the split-dropout runs, validation
#   bash tools/tts_results.sh split     # the error split: RUN with predicted and reference durations, the regressor
#                                       # run (ablate_regressor), validation then test -> results/tts/split/
#   bash tools/tts_results.sh split_table  # split's and continuation's rows as one table (tools/tts_split_table.py)
#                                       # -> results/tts/split/table.{md,csv,json}
#   bash tools/tts_results.sh continuation  # WER first 3 words vs the rest, the prompt-end jump, own vs another
#                                       # utterance's prompt (test) -> results/tts/split/test_prompt_source
#   bash tools/tts_results.sh beyond    # issue 36: autoguidance vs CFG at NFE 16, MeanFlow at 1/2/4 jumps (WER, RTF)
#                                       # -> results/tts/beyond/
#   bash tools/tts_results.sh bench     # RTF of the old and the new synthesis path, side by side -> bench/results/
#   bash tools/tts_results.sh before    # the first recipe (configs/tts/espeak_cpu_2500.yaml), whose committed
#                                       # numbers are results/tts/{continuation,text-only}.*: retrain and re-score it
#   bash tools/tts_results.sh short     # the first recipe's continuation with a 1.5 s prompt
#   bash tools/tts_results.sh sample    # results/tts/sample.wav for a person to listen to (the checkpoint's defaults:
#                                       # ancestral T = 0.5, w = 2, NFE 16 on the sway grid)
# Every gf evaluate here goes through $EVAL, which --resume's it: a rerun computes only the cells (weights hash +
# settings) not in its table.
# N (default: all) limits the utterances per mode; W the guidance weight of `tune`'s later sweeps (`wer` takes its
# weights from gf select on the validation tables, not from the environment); MODES (default "text-only continuation") the modes of `tune` and `wer`, e.g. one per process.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
GF=.venv/bin/gf
PY=.venv/bin/python
RUN=${RUN:-runs/tts/espeak_cpu}
W=${W:-2}
EVAL="$GF evaluate --task tts --resume"  # every evaluation below: reruns reuse the cells their table has
NARG=$([ -n "${N:-}" ] && echo "--num-utterances $N" || echo "")
VAL="--split val --no-progress $NARG"
# the setting that minimises the validation WER of $RUN's weights in results/tts/val/$1 (tune_w), its fields $2
pick() { $GF select --val "results/tts/val/$1" --ckpt "$RUN" --metric wer --minimize --print "$2"; }
unique() { echo "$1" | tr , '\n' | awk '!seen[$0]++' | paste -sd, -; }  # 1,2,2 -> 1,2
ALL_LEVERS="reference min_frames no_join mask_70 uniform_time constant_lr wide deep"  # the levers results/README.md reports
COND_LEVERS="text_encoder phone_position prior prior_source split_dropout conditioning"  # issue 37's, then regressor
# where a lever's run lives: "recipe" is $RUN itself (the `train` stage, configs/tts/espeak_cpu.yaml), the reference of
# the conditioning levers (trained at the same steps, precision and machine); every other lever runs/tts/ablate_<lever>
lever_dir() { if [ "$1" = recipe ]; then echo "$RUN"; else echo "runs/tts/ablate_$1"; fi; }
case "${1:-wer}" in
  data)
    $PY tools/make_tts_corpus.py --out data/tts/espeak --seed 0
    ;;
  train)
    $GF fit -c configs/tts/espeak_cpu.yaml --trainer.default_root_dir "$RUN"
    ;;
  steps)
    # every saved checkpoint on 40 validation utterances (text-only, Euler at w = 2, the WER callback's sampler):
    # the learning curve's second line (results/tts/recipe_5000_at_2500/val/text-only_steps_a / _b were two halves
    # of this, run side by side)
    for c in "$RUN"/checkpoints/epoch=*-step=*.ckpt; do
      $EVAL --ckpt "$c" --split val --num-utterances 40 --mode text-only --guidance 2 --solver euler \
        --nfe 16 --time-grid sway:-1 --no-progress --out results/tts/val/text-only_steps
    done
    ;;
  curve)
    $PY tools/tts_curve.py --run "$RUN" --out results/tts/learning_curve --eval-rows results/tts/val/text-only_steps*.json
    ;;
  tune|tune_w)
    mkdir -p results/tts/val
    for mode in ${MODES:-text-only continuation}; do
      P=$([ "$mode" = continuation ] && echo "--prompt-seconds 1" || echo "")
      # guidance weight (euler NFE 16 on the sway grid: the recipe's sampler)
      $EVAL --ckpt "$RUN" $VAL --mode $mode $P --guidance 1,1.5,2,2.5,3 --solver euler --nfe 16 \
        --time-grid sway:-1 --out "results/tts/val/${mode}_w"
      # and for the recipe's sampler (ancestral, T = 0.5)
      $EVAL --ckpt "$RUN" $VAL --mode $mode $P --guidance 1.5,2,2.5,3 --solver ancestral \
        --temperature 0.5 --nfe 16 --time-grid sway:-1 --out "results/tts/val/${mode}_ancestral_w"
      if [ "$1" = tune_w ]; then continue; fi
      if [ "$mode" = continuation ]; then  # the continuation prompt: the sway grid against the uniform one
        $EVAL --ckpt "$RUN" $VAL --mode $mode $P --guidance "$W" --solver euler --nfe 16 \
          --time-grid uniform --out "results/tts/val/${mode}_grid"
        continue
      fi
      # time grid x NFE
      $EVAL --ckpt "$RUN" $VAL --mode $mode --guidance "$W" --solver euler --nfe 8,16,32 \
        --time-grid uniform,sway:-1 --out "results/tts/val/${mode}_grid"
      # midpoint at NFE 16, the stochastic samplers at T = 0.5, the guidance interval (no null forward after t = 0.5)
      $EVAL --ckpt "$RUN" $VAL --mode $mode --guidance "$W" --solver midpoint,ancestral,sde --nfe 16 \
        --temperature 0.5 --time-grid sway:-1 --out "results/tts/val/${mode}_samplers"
      $EVAL --ckpt "$RUN" $VAL --mode $mode --guidance "interval:$W:0:0.5" --solver euler --nfe 16 \
        --time-grid sway:-1 --out "results/tts/val/${mode}_interval"
      # Griffin-Lim iterations (the floor is re-scored through them)
      $EVAL --ckpt "$RUN" $VAL --mode $mode --guidance "$W" --solver euler --nfe 16 \
        --time-grid sway:-1 --vocoder griffinlim:32 --out "results/tts/val/${mode}_gl32"
    done
    ;;
  tune_noise)
    # the source's std nu (N(0, nu^2 I), Grad-TTS / Glow-TTS's temperature) for the ODE (Euler; NOISES, default
    # 0.5,0.7,1) and the ancestral temperature T (TEMPS, default 0.25,0.5: the ancestral step from t = 0 reads the
    # starting noise only through x1_hat, so nu does little there), w = 2, NFE 16 on the sway grid, validation (40
    # utterances; the error split found the regressor's mean mel clearer than the flow's samples)
    # -> results/tts/val/${mode}_noise
    for mode in ${MODES:-text-only continuation}; do
      P=$([ "$mode" = continuation ] && echo "--prompt-seconds 1" || echo "")
      V=(--ckpt "$RUN" --split val --num-utterances 40 --mode $mode $P --guidance 2 --nfe 16 --time-grid sway:-1 \
         --no-progress --out "results/tts/val/${mode}_noise")
      $EVAL "${V[@]}" --solver euler --noise-std "${NOISES:-0.5,0.7,1}"
      $EVAL "${V[@]}" --solver ancestral --temperature "${TEMPS:-0.25,0.5}"
    done
    ;;
  wer)
    for mode in ${MODES:-text-only continuation}; do
      # the settings chosen on validation (`tune_w`'s tables results/tts/val/${mode}_w and ${mode}_ancestral_w) by
      # gf select: the lowest validation WER (at 2,500 steps: w = 3 for Euler and 2.5 for ancestral, both modes;
      # the 5,000-step schedule's step-2,500 checkpoint had chosen 2.5 text-only, 2 continuation)
      W_EULER=$(pick "${mode}_w" guidance)
      ANC=$(pick "${mode}_ancestral_w" solver,temperature,guidance)  # the recipe's sampler, ancestral T = 0.5
      read -r S_ANC T_ANC W_ANC <<< "$ANC"
      # unguided, the WER callback's w = 2 (text-only) and the w chosen on validation
      WM=$([ "$mode" = text-only ] && echo "1,2,$W_EULER" || echo "1,$W_EULER")
      $EVAL --ckpt "$RUN" --mode "$mode" --prompt-seconds 3 --guidance "$(unique "$WM")" --solver euler \
        --nfe 16 --time-grid sway:-1 $NARG --no-progress --out "results/tts/espeak_cpu_$mode"
      # the ancestral sampler at w = 2 and at its w chosen on validation
      $EVAL --ckpt "$RUN" --mode "$mode" --prompt-seconds 3 --guidance "$(unique "2,$W_ANC")" \
        --solver "$S_ANC" --temperature "$T_ANC" --nfe 16 --time-grid sway:-1 $NARG --no-progress \
        --out "results/tts/espeak_cpu_$mode"
    done
    ;;
  select)
    # the choices of `wer` and their test WER, per mode and sampler -> results/tts/selected.{csv,json}
    V=results/tts/val
    $GF select --val "$V/text-only_w,$V/text-only_ancestral_w,$V/continuation_w,$V/continuation_ancestral_w" \
      --ckpt "$RUN" --test results/tts/espeak_cpu_text-only,results/tts/espeak_cpu_continuation --metric wer --minimize \
      --group-by mode,solver --out results/tts/selected
    ;;
  ablate)
    # one lever each against the reference (the recipe itself), all at STEPS (default 2,500) steps
    mkdir -p runs/tts
    lever_args() {
      CFG=configs/tts/espeak_cpu.yaml
      case "$1" in
        reference) ARGS=() ;;                                                     # configs/tts/espeak_cpu.yaml
        min_frames) ARGS=(--data.init_args.min_frames 128) ;;                     # crops of 128-704 frames, not all 704
        no_join) ARGS=(--data.init_args.join 1 --data.init_args.max_frames 256) ;;  # the first recipe's crops
        mask_70) ARGS=(--model.init_args.mask_fraction "[0.7, 1.0]") ;;            # the first recipe's masks
        uniform_time) ARGS=(--model.init_args.train_time uniform) ;;              # t ~ U(0, 1) in training
        constant_lr) ARGS=(--model.init_args.lr_scheduler null) ;;                # no warmup, no decay
        # width against depth at about the recipe's cost per step: 75 steps side by side on one thread each ran the
        # recipe's net at 0.198 steps/s, wide 0.201, deep 0.193; the 1,500-step runs side by side: wide 0.36, deep 0.33
        wide) ARGS=(--model.init_args.net.init_args.d_model 240 --model.init_args.net.init_args.num_layers 4) ;;
        deep) ARGS=(--model.init_args.net.init_args.d_model 160 --model.init_args.net.init_args.num_layers 8) ;;
        # the conditioning levers (issue 37; docs/tts.md "Conditioning levers"), one at a time, then combined
        text_encoder) ARGS=(--model.init_args.net.init_args.text_encoder_layers 4) ;;  # ConvNeXt over the phones
        phone_position) ARGS=(--model.init_args.net.init_args.phone_position true) ;;  # where a frame sits in its phone
        prior) ARGS=(--model.init_args.net.init_args.prior true) ;;                    # a mel mean with its own loss
        prior_source) ARGS=(--model.init_args.net.init_args.prior true --model.init_args.prior_source true) ;;  # N(mu, I)
        split_dropout) ARGS=(--model.init_args.p_drop_text 0.1 --model.init_args.p_drop_prompt 0.1) ;;  # w_text, w_prompt
        conditioning) ARGS=(--model.init_args.net.init_args.text_encoder_layers 4
                            --model.init_args.net.init_args.phone_position true --model.init_args.net.init_args.prior true
                            --model.init_args.p_drop_text 0.1 --model.init_args.p_drop_prompt 0.1) ;;
        # the same net, conditioning and steps trained as a regressor (the error split's "conditioning alone")
        regressor) ARGS=(); CFG=configs/tts/espeak_regressor_cpu.yaml ;;
        recipe) echo "tts_results.sh ablate: lever 'recipe' is \$RUN ($RUN), trained by the train stage" >&2; return 2 ;;
        *) echo "tts_results.sh ablate: unknown lever '$1' (reference, min_frames, no_join, mask_70, uniform_time," \
             "constant_lr, wide, deep, $COND_LEVERS, regressor)" >&2; return 2 ;;
      esac
    }
    for lever in ${LEVERS:-$ALL_LEVERS}; do lever_args "$lever"; done  # every name known before any run starts
    for lever in ${LEVERS:-$ALL_LEVERS}; do
      lever_args "$lever"
      # one after the other on both threads, or with SIDE=1 side by side on one thread each, so that both see the
      # same machine (here: 0.33-0.39 steps/s each side by side, 0.59 alone on a slow day, 1.0-1.1 on a good one).
      # Every lever runs all STEPS: the recipe's max_time (90 min) is a safety stop that would end a run slowed by
      # another job early, at a step with no checkpoint (two lever runs stopped at steps 2,086 and 2,117 that way);
      # the wall time each took is in the lever table instead
      ARGS+=(--trainer.max_time null)
      # a run cut off before STEPS resumes from its last.ckpt (its learning curve's wall time leaves out the gap)
      [ -f "runs/tts/ablate_$lever/checkpoints/last.ckpt" ] && ARGS+=(--ckpt_path last)
      if [ -n "${SIDE:-}" ]; then
        GF_NUM_THREADS=1 $GF fit -c "$CFG" --trainer.max_steps "${STEPS:-2500}" \
          --trainer.default_root_dir "runs/tts/ablate_$lever" "${ARGS[@]}" > "runs/tts/ablate_$lever.log" 2>&1 &
      else
        $GF fit -c "$CFG" --trainer.max_steps "${STEPS:-2500}" \
          --trainer.default_root_dir "runs/tts/ablate_$lever" "${ARGS[@]}" > "runs/tts/ablate_$lever.log" 2>&1
      fi
    done
    wait
    ;;
  ablate_wer)
    mkdir -p results/tts/ablation
    for lever in ${LEVERS:-$ALL_LEVERS}; do
      for mode in ${MODES:-text-only continuation}; do
        P=$([ "$mode" = continuation ] && echo "--prompt-seconds 1" || echo "")
        if [ "$lever" = regressor ]; then  # its one prediction (solver regress), unguided
          VS=(--guidance 1 --solver regress); TS=(--guidance 1 --solver regress)
        else
          S=$([ "$mode" = continuation ] && echo "${CONT_SOLVERS:-euler,ancestral}" || echo euler,ancestral)
          T=$([[ "$S" == *ancestral* ]] && echo "--temperature 0.5" || echo "")  # only a stochastic solver reads it
          VS=(--guidance 2 --solver euler --nfe 16 --time-grid sway:-1)
          TS=(--guidance 2 --solver "$S" $T --nfe 16 --time-grid sway:-1)
        fi
        $EVAL --ckpt "$(lever_dir "$lever")" --split val --num-utterances 40 --mode $mode $P "${VS[@]}" \
          --no-progress --out "results/tts/ablation/val_${lever}_$mode"
        P=$([ "$mode" = continuation ] && echo "--prompt-seconds 3" || echo "")
        $EVAL --ckpt "$(lever_dir "$lever")" $NARG --mode $mode $P "${TS[@]}" --no-progress \
          --out "results/tts/ablation/test_${lever}_$mode"
      done
    done
    ;;
  ablate_table)
    for lever in ${LEVERS:-$ALL_LEVERS}; do
      if [ -d "$(lever_dir "$lever")/logs" ]; then
        $PY tools/tts_curve.py --run "$(lever_dir "$lever")" --out "results/tts/ablation/curve_$lever"
      fi
    done
    $PY tools/tts_ablation_table.py --levers ${LEVERS:-$ALL_LEVERS} --out "results/tts/ablation/${TABLE:-table}" \
      | tee "results/tts/ablation/${TABLE:-table}.md"
    ;;
  parts_w)
    # separate guidance for text and prompt (runs trained with p_drop_text / p_drop_prompt: LEVERS, default
    # split_dropout conditioning): w_text x w_prompt on validation continuation (40 utterances, Euler NFE 16)
    mkdir -p results/tts/ablation
    GRID=""
    for wt in 1 2 3; do for wp in 1 1.5 2 3; do GRID="$GRID,parts:text=$wt:prompt=$wp"; done; done
    for lever in ${LEVERS:-split_dropout conditioning}; do
      $EVAL --ckpt "runs/tts/ablate_$lever" --split val --num-utterances 40 --mode continuation --prompt-seconds 1 \
        --guidance "${GRID#,}" --solver euler --nfe 16 --time-grid sway:-1 --no-progress \
        --out "results/tts/ablation/val_${lever}_parts"
    done
    ;;
  split)
    # where the error comes from (issue 37): the recipe's run with the duration model's and the reference durations,
    # and the same net trained as a regressor (LEVERS=regressor ablate first), both modes; validation (40
    # utterances, Euler and the recipe's ancestral T = 0.5, w = 2, NFE 16, sway) then test (TEST_SOLVERS, default
    # euler,ancestral; the regressor at REG_TEST_W, default 1,2). SPLIT_PARTS (default "flow regressor") picks the
    # rows, e.g. one per process.
    mkdir -p results/tts/split
    for mode in ${MODES:-text-only continuation}; do
      for split in val test; do
        if [ "$split" = val ]; then SP=(--split val --num-utterances 40); PS=1; else SP=($NARG); PS=3; fi
        P=$([ "$mode" = continuation ] && echo "--prompt-seconds $PS" || echo "")
        SOLV=$([ "$split" = val ] && echo euler,ancestral || echo "${TEST_SOLVERS:-euler,ancestral}")
        RW=$([ "$split" = val ] && echo 1,2 || echo "${REG_TEST_W:-1,2}")
        for part in ${SPLIT_PARTS:-flow regressor}; do
          if [ "$part" = flow ]; then
            $EVAL --ckpt "$RUN" "${SP[@]}" --mode $mode $P --durations predicted,reference --guidance 2 \
              --solver "$SOLV" --temperature 0.5 --nfe 16 --time-grid sway:-1 --no-progress \
              --out "results/tts/split/${split}_flow_$mode"
          elif [ "$part" = regressor ]; then
            if [ ! -d runs/tts/ablate_regressor ]; then
              echo "tts_results.sh split: runs/tts/ablate_regressor is missing (LEVERS=regressor ... ablate first)" >&2
              exit 2
            fi
            $EVAL --ckpt runs/tts/ablate_regressor "${SP[@]}" --mode $mode $P --durations predicted,reference \
              --guidance "$RW" --solver regress --no-progress --out "results/tts/split/${split}_regressor_$mode"
          else
            echo "tts_results.sh split: unknown part '$part' in SPLIT_PARTS (flow, regressor)" >&2; exit 2
          fi
        done
      done
    done
    ;;
  split_table)
    # the error split's table (split's and continuation's rows of RUN and the regressor) -> results/tts/split/table
    REG=(); [ -d runs/tts/ablate_regressor ] && REG=(--regressor runs/tts/ablate_regressor)
    $PY tools/tts_split_table.py --flow "$RUN" "${REG[@]}" --out results/tts/split/table
    ;;
  continuation)
    # why continuation trails text-only (issue 37): WER on the first 3 words after the prompt against the rest, the
    # level jump at the prompt's end, and a prompt from another utterance of the same speaker (Voicebox's zero-shot
    # setting) beside the utterance's own; test, the recipe's sampler
    mkdir -p results/tts/split
    # (PROMPT_SOURCES=other: only the other utterance's prompt; split_table takes the own prompt's row from split's
    # test_flow_continuation, the same setting)
    $EVAL --ckpt "$RUN" $NARG --mode continuation --prompt-seconds 3 --prompt-source "${PROMPT_SOURCES:-same,other}" --first-words 3 \
      --guidance 2 --solver ancestral --temperature 0.5 --nfe 16 --time-grid sway:-1 --no-progress \
      --out results/tts/split/test_prompt_source
    ;;
  beyond)
    # issue 36 on speech: autoguidance (the guide: RUN's step-GUIDE_STEP checkpoint, default 1000) against CFG at
    # NFE 16 (the recipe's ancestral T = 0.5), and the one-step model (configs/tts/espeak_meanflow_cpu.yaml, trained
    # here first if missing) at 1, 2, 4 jumps. BEYOND (default "cfg auto meanflow") picks the methods. w is chosen on
    # validation (40 utterances, w 1-3) per method by gf select, then the test rows at that w (TEST_W: a fixed list
    # instead), and tools/quality_nfe.py tabulates the test row of each method's validation choice.
    mkdir -p results/tts/beyond
    MF=${MF_RUN:-runs/tts/espeak_meanflow_cpu}
    PARTS=" ${BEYOND:-cfg auto meanflow} "
    if [[ "$PARTS" == *" meanflow "* ]] && [ ! -d "$MF/checkpoints" ]; then
      $GF fit -c configs/tts/espeak_meanflow_cpu.yaml --trainer.default_root_dir "$MF"
    fi
    G=$(ls "$RUN"/checkpoints/*-step=${GUIDE_STEP:-1000}.ckpt | head -n 1)
    ANC=(--solver ancestral --temperature 0.5 --nfe 16 --time-grid sway:-1 --no-progress)
    for mode in ${MODES:-text-only continuation}; do
      V="results/tts/beyond/val_$mode"
      for split in val test; do
        if [ "$split" = val ]; then SP=(--split val --num-utterances 40); PS=1; else SP=($NARG); PS=3; fi
        P=$([ "$mode" = continuation ] && echo "--prompt-seconds $PS" || echo "")
        # the w of a method: the grid on validation, its validation choice (or TEST_W) on test
        wof() {  # $1: the --ckpt of the method's rows, $2: its guide ("-" for none)
          if [ "$split" = val ]; then echo 1,1.5,2,3; elif [ -n "${TEST_W:-}" ]; then echo "$TEST_W"; else
            $GF select --val "$V" --ckpt "$1" --metric wer --minimize --group-by guide --print guide,guidance |
              awk -v g="$2" '($1 == "-") == (g == "-") {print $2}'; fi
        }
        if [[ "$PARTS" == *" cfg "* ]]; then
          $EVAL --ckpt "$RUN" "${SP[@]}" --mode $mode $P --guidance "$(wof "$RUN" -)" "${ANC[@]}" \
            --out "results/tts/beyond/${split}_$mode"
        fi
        if [[ "$PARTS" == *" auto "* ]]; then
          $EVAL --ckpt "$RUN" --guide-ckpt "$G" "${SP[@]}" --mode $mode $P --guidance "$(wof "$RUN" guide)" \
            "${ANC[@]}" --out "results/tts/beyond/${split}_$mode"
        fi
        if [[ "$PARTS" == *" meanflow "* ]]; then
          if [ "$split" = val ] || [ -n "${TEST_W:-}" ]; then
            $EVAL --ckpt "$MF" "${SP[@]}" --mode $mode $P --guidance "$([ "$split" = val ] && echo 1,1.5,2,3 || echo "$TEST_W")" --solver meanflow \
              --steps 1,2,4 --no-progress --out "results/tts/beyond/${split}_$mode"
          else  # each jump count at its own validation choice
            $GF select --val "$V" --ckpt "$MF" --metric wer --minimize --group-by steps --print steps,guidance |
              while read -r ST MW; do
                $EVAL --ckpt "$MF" "${SP[@]}" --mode $mode $P --guidance "$MW" --solver meanflow --steps "$ST" \
                  --no-progress --out "results/tts/beyond/${split}_$mode"
              done
          fi
        fi
      done
      NAMES=(--name "$RUN=flow" --name "step=${GUIDE_STEP:-1000}=step-${GUIDE_STEP:-1000}")
      [[ "$PARTS" == *" meanflow "* ]] && NAMES+=(--name "$MF=MeanFlow")
      $PY tools/quality_nfe.py --val "$V.json" --rows "results/tts/beyond/test_$mode.json" \
        --metric wer --minimize "${NAMES[@]}" --out "results/tts/beyond/best_$mode"
    done
    ;;
  bench)
    $PY bench/tts_rtf.py --ckpt "$RUN"
    ;;
  before)
    $GF fit -c configs/tts/espeak_cpu_2500.yaml
    for mode in continuation text-only; do
      $EVAL --ckpt runs/tts/espeak_cpu_2500 --mode "$mode" --prompt-seconds 3 \
        --guidance 1.0,1.4,1.8,2.2,2.6,3.0 --nfe 32 --solver midpoint $NARG --out "results/tts/$mode"
    done
    ;;
  short)
    # the first recipe's continuation with a 1.5 s prompt (results/README.md, "The first recipe")
    $EVAL --ckpt runs/tts/espeak_cpu_2500 --mode continuation --prompt-seconds 1.5 \
      --guidance 1.0,1.8,3.0 --nfe 32 --solver midpoint $NARG --out results/tts/continuation_p1.5
    ;;
  sample)
    $GF sample --task tts --ckpt "$RUN" --text "Flow matching with guidance speaks more clearly." \
      --out results/tts/sample.wav
    ;;
  *)
    echo "usage: bash tools/tts_results.sh data|train|steps|curve|tune|tune_w|tune_noise|wer|select|ablate|ablate_wer|ablate_table|parts_w|split|split_table|continuation|beyond|bench|before|short|sample" >&2; exit 2
    ;;
esac
