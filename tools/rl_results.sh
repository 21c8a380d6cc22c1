#!/usr/bin/env bash
# The offline-RL results (results/README.md "Offline RL"), on hopper data made here, with the CPU configs.
#   bash tools/rl_results.sh data        # hopper medium + medium-replay (PPO 200k steps, 200k transitions; ~6 min)
#   bash tools/rl_results.sh train       # flow + diffusion on hopper-medium, flow on hopper-medium-replay (seed 0)
#   SEED=1 bash tools/rl_results.sh train   # another training seed (runs/d4rl/*_s1); CONFIGS="hopper_medium_flow" picks configs
#   bash tools/rl_results.sh seeds       # the guidance tables over training seeds 0,1,2 (mean and spread across seeds)
#   bash tools/rl_results.sh guidance    # normalized return vs w in 1..3 (tab:guidance_rl), next to the data's
#   bash tools/rl_results.sh steps       # return vs K for flow euler/midpoint and DDPM/DDIM (fig:locomotion_diffusion_step_comparison)
#   bash tools/rl_results.sh ddimeps     # the DDIM (eps) column of "steps" again with ADM's from_x1 convention (the default now)
#   bash tools/rl_results.sh speed       # ms per plan vs K at batch 20 and the speedup at equal return (fig:locomotion_time_comparison)
#   bash tools/rl_results.sh plan        # the plan figure (fig:hopper_traj)
#   bash tools/rl_results.sh diffusion_v # the baseline trained with v-prediction (8k steps) at K = 5, 20, 200
#   bash tools/rl_results.sh rtgnoise    # flow on hopper-medium: target return 0.5 / 0.9 x w 1 / 2 x noise std 0.1 / 1
# The controlled comparison (results/README.md "Flow vs DDPM, controlled"; tools/rl_compare.py):
#   bash tools/rl_results.sh compare_train   # flow, DDPM-v, DDPM-eps (and the flow on DDPM-v's training side) x SEEDS, 16k steps
#     (METHODS="diffusion_v_ot": v-prediction on the flow's FM-OT path and uniform t, the parametrisation alone)
#   bash tools/rl_results.sh compare         # validation sweep, selection, test episodes, table, speedup, figure
#   bash tools/rl_results.sh compare_tables  # selection, tables, speedup, figures and the validation table again from
#     the rows there (no training, no evaluation; OUT=DIR: from a copy of results/rl/compare in DIR, to diff)
#   bash tools/rl_results.sh compare_grid    # the flows' K = 10 validation sweep on DDPM-v's noise levels (snr-cosine:200)
#   bash tools/rl_results.sh compare_valtable  # the validation sweep as a markdown table (each method with those of SEEDS it has)
#   bash tools/rl_results.sh compare_curves  # return vs training step (2k, 4k, 8k, 16k) at each method's best sampler
#   bash tools/rl_results.sh walker          # walker2d-medium: data, flow and DDPM-v (seed 0), the flow's K = 10 and DDPM-v's K = 100
# EPISODES (default 20) episodes per cell; STEPS_REPLAN (default 4) replans every 4 env steps in the K ablation,
# which on 2 CPU cores is what makes K = 200 affordable (the guidance table replans every step, as the paper).
# Tables are written after every cell and --resume keeps the cells already computed. Outputs: results/rl/.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
GF=.venv/bin/gf
PY=.venv/bin/python
EP=${EPISODES:-20}
SEED=${SEED:-0}
SUF=$([ "$SEED" = 0 ] && echo "" || echo "_s$SEED")
run() { echo "runs/d4rl/$1_cpu$SUF"; }
case "${1:-guidance}" in
  data)
    $PY tools/make_d4rl_dataset.py --env Hopper-v5 --kind medium --seed 0 --transitions 200000 --out data/d4rl/hopper-medium-s0.hdf5
    $PY tools/make_d4rl_dataset.py --env Hopper-v5 --kind medium-replay --seed 0 --transitions 200000 --out data/d4rl/hopper-medium-replay-s0.hdf5
    ;;
  train)
    for cfg in ${CONFIGS:-hopper_medium_flow hopper_medium_diffusion hopper_medium_replay_flow}; do
      [ -f "$(run $cfg)/checkpoints/last.ckpt" ] && continue
      $GF fit -c configs/d4rl/${cfg}_cpu.yaml --seed_everything "$SEED" --trainer.default_root_dir "$(run $cfg)"
    done
    ;;
  guidance)
    for ds in medium medium_replay; do
      $GF evaluate --task rl --replan-every 1 --ckpt "$(run hopper_${ds}_flow)" --episodes "$EP" --rtg 0.8 \
        --guidance 1.0,1.5,2.0,2.5,3.0 --steps 10 --solver euler --noise-std 1.0 \
        --out results/rl/hopper_${ds}_guidance$SUF --resume
    done
    # the setting that the target-return / noise sweep (rtgnoise) found best: in-distribution target, nu = 0.1
    $GF evaluate --task rl --replan-every 1 --ckpt "$(run hopper_medium_flow)" --episodes "$EP" --rtg 0.5 --guidance 1.0,1.5,2.0,2.5,3.0 \
      --steps 10 --solver euler --noise-std 0.1 --out results/rl/hopper_medium_guidance_nu01$SUF --resume
    $GF evaluate --task rl --replan-every 1 --ckpt "$(run hopper_medium_replay_flow)" --episodes "$EP" --rtg 0.5 --guidance 1.0,2.0 \
      --steps 10 --solver euler --noise-std 0.1 --out results/rl/hopper_medium_replay_guidance_nu01$SUF --resume
    ;;
  steps)
    K=${K:-1,2,5,10,20,50,100,200}
    # (the diffusion cells below were run with K in decreasing order; the order does not change a cell; their DDIM
    # keeps the raw eps after clipping, the default then: results/README.md "Offline RL")
    R=${STEPS_REPLAN:-4}
    $GF evaluate --task rl --ckpt "$(run hopper_medium_flow)" --episodes "$EP" --rtg 0.8 --guidance "${W_FLOW:-1.5}" \
      --steps "$K" --solver euler --noise-std 1.0 --replan-every "$R" \
      --out results/rl/hopper_medium_steps_flow$SUF --resume
    # midpoint costs 2 NFE per step: up to K = 100 (200 NFE)
    $GF evaluate --task rl --ckpt "$(run hopper_medium_flow)" --episodes "$EP" --rtg 0.8 --guidance "${W_FLOW:-1.5}" \
      --steps "${K_MID:-1,2,5,10,20,50,100}" --solver midpoint --noise-std 1.0 --replan-every "$R" \
      --out results/rl/hopper_medium_steps_flow$SUF --resume
    $GF evaluate --task rl --ckpt "$(run hopper_medium_diffusion)" --episodes "$EP" --rtg 0.8 --guidance "${W_DIFF:-2.0}" \
      --steps "$K" --solver ddpm,ddim --temperature 0.5 --noise-std 1.0 --replan-every "$R" --clip-x1 5 --ddim-eps raw \
      --out results/rl/hopper_medium_steps_diffusion$SUF --resume
    $PY tools/plot_rl_steps.py results/rl/hopper_medium_steps_flow$SUF.json results/rl/hopper_medium_steps_diffusion_v$SUF.json results/rl/hopper_medium_steps_diffusion_v_ddim$SUF.json \
      results/rl/hopper_medium_steps_diffusion$SUF.json --out results/rl/hopper_medium_steps$SUF.png
    ;;
  ddimeps)  # DDIM-eps with from_x1 (ADM; the default since the image baseline showed raw breaking guided sampling)
    R=${STEPS_REPLAN:-4}
    $GF evaluate --task rl --ckpt "$(run hopper_medium_diffusion)" --episodes "$EP" --rtg 0.8 --guidance "${W_DIFF:-2.0}" \
      --steps "${K:-1,2,5,10,20,50,100,200}" --solver ddim --noise-std 1.0 --replan-every "$R" --clip-x1 5 --ddim-eps from_x1 \
      --out results/rl/hopper_medium_steps_diffusion$SUF --resume
    ;;
  diffusion_v)  # the baseline with v-prediction instead of eps (the parametrisation fix of the image baseline)
    [ -f runs/d4rl/hopper_medium_diffusion_v_cpu/checkpoints/last.ckpt ] || $GF fit -c configs/d4rl/hopper_medium_diffusion_cpu.yaml \
      --model.init_args.prediction v --trainer.default_root_dir runs/d4rl/hopper_medium_diffusion_v_cpu
    $GF evaluate --task rl --ckpt runs/d4rl/hopper_medium_diffusion_v_cpu --episodes "$EP" --rtg 0.8 --guidance 2.0 \
      --steps 20,5,1,2,10,50,100,200 --solver ddpm --temperature 0.5 --noise-std 1.0 --replan-every 4 --clip-x1 5 \
      --out results/rl/hopper_medium_steps_diffusion_v --resume
    $GF evaluate --task rl --ckpt runs/d4rl/hopper_medium_diffusion_v_cpu --episodes "$EP" --rtg 0.8 --guidance 2.0 \
      --steps 20,5 --solver ddim --noise-std 1.0 --replan-every 4 --clip-x1 5 \
      --out results/rl/hopper_medium_steps_diffusion_v_ddim --resume
    ;;
  speed)
    $PY bench/plan_speed.py --batch 20 --out bench/results/plan_speed \
      --returns results/rl/hopper_medium_steps_flow$SUF.json results/rl/hopper_medium_steps_diffusion$SUF.json
    ;;
  rtgnoise)
    $GF evaluate --task rl --replan-every 1 --ckpt "$(run hopper_medium_flow)" --episodes "$EP" --rtg 0.5,0.9 --guidance 1.0,2.0 \
      --steps 10 --solver euler --noise-std 0.1,1.0 --out results/rl/hopper_medium_rtg_noise$SUF --resume
    ;;
  seeds)  # hopper-medium flow over training seeds 0,1,2: train the missing seeds, run both guidance settings, aggregate
    for s in ${SEEDS:-0 1 2}; do
      suf=$([ "$s" = 0 ] && echo "" || echo "_s$s")
      d=runs/d4rl/hopper_medium_flow_cpu$suf
      [ -f "$d/checkpoints/last.ckpt" ] || $GF fit -c configs/d4rl/hopper_medium_flow_cpu.yaml --seed_everything "$s" --trainer.default_root_dir "$d"
      $GF evaluate --task rl --replan-every 1 --ckpt "$d" --episodes "$EP" --rtg 0.8 --guidance 1.0,1.5,2.0,2.5,3.0 --steps 10 --solver euler \
        --noise-std 1.0 --out results/rl/hopper_medium_guidance$suf --resume
      $GF evaluate --task rl --replan-every 1 --ckpt "$d" --episodes "$EP" --rtg 0.5 --guidance 1.0,1.5,2.0,2.5,3.0 --steps 10 --solver euler \
        --noise-std 0.1 --out results/rl/hopper_medium_guidance_nu01$suf --resume
    done
    $PY tools/rl_seed_table.py results/rl/hopper_medium_guidance results/rl/hopper_medium_guidance_nu01 --seeds ${SEEDS:-0 1 2} \
      --out results/rl/hopper_medium_guidance_seeds
    ;;
  plan)
    $PY tools/plot_plan.py --ckpt "$(run hopper_medium_flow)" --data data/d4rl/hopper-medium-s0.hdf5 \
      --rtg 0.8 --guidance 3.0 --out results/rl/hopper_plan.png
    ;;
  compare_train)  # 16,000 steps each; checkpoints every 2,000 (the learning curves read them; a rerun resumes)
    for s in ${SEEDS:-0 1 2}; do
      suf=$([ "$s" = 0 ] && echo "" || echo "_s$s")
      for m in ${METHODS:-flow diffusion_v diffusion flow_ddpmt}; do
        d=runs/d4rl/hopper_medium_${m}_cpu$suf
        ls "$d"/checkpoints/*-step=16000.ckpt >/dev/null 2>&1 && continue
        extra=()
        cfg=$m
        # the flow on DDPM-v's training side: Decision Diffuser's 200 cosine noise levels and v-prediction's weighting
        [ "$m" = flow_ddpmt ] && { cfg=flow; extra=(--model.init_args.train_time knots:cosine:200 --model.init_args.loss_weighting v); }
        # DDPM-v's parametrisation on the flow's side: v-prediction on the FM-OT path with t ~ U[0, 1]
        [ "$m" = diffusion_v_ot ] && { cfg=diffusion_v; extra=(--model.init_args.scheduler '{"class_path": "gf.paths.CondOTScheduler"}'); }
        # a run stopped part way (a session's end) goes on exactly from its last checkpoint (every 2,000 steps)
        [ -f "$d/checkpoints/last.ckpt" ] && extra+=(--ckpt_path last)
        GF_NUM_THREADS=${GF_NUM_THREADS:-1} $GF fit -c configs/d4rl/hopper_medium_${cfg}_cpu.yaml --seed_everything "$s" \
          --trainer.default_root_dir "$d" --trainer.max_steps 16000 "${extra[@]}"
      done
    done
    ;;
  compare)  # the committed table: K = 10 validation sweep, selection on the seeds' mean, test episodes, table, figure
    C="$PY tools/rl_compare.py --methods ${METHODS:-flow ddpm_v} --seeds ${SEEDS:-0 1 2} --step ${STEP:-16000}"
    T="$PY tools/rl_compare.py test --seeds ${SEEDS:-0 1 2} --step ${STEP:-16000}"
    $C validate --k "${K_VAL:-10}"
    $C select
    $C test --k 10   # every sampler at K = 10
    # the K sweep with the sampler chosen on validation (best), and DDPM-v's ddpm, Decision Diffuser's sampler; each
    # K at the (w, T) chosen at K = 10
    $T --methods flow --k 1,2,5,20,50,100 --samplers best
    $T --methods ddpm_v --k 1,2,5,20,50,100 --samplers best,ddpm
    $C table --k 1,2,5,10,20,50,100
    # the headline cells again with replanning at every env step (the paper's loop)
    $T --methods flow --k 10 --samplers best --replan-every 1 --kind test_replan1
    $T --methods ddpm_v --k 100 --samplers ddpm --replan-every 1 --kind test_replan1
    $C table --k 10,100 --replan-every 1 --kind test_replan1
    ;;
  compare_tables)  # what `compare` and `compare_valtable` write after their evaluations, from the rows alone
    C="$PY tools/rl_compare.py"
    O="--out ${OUT:-results/rl/compare} --seeds ${SEEDS:-0 1 2} --step ${STEP:-16000}"
    $C select --methods flow ddpm_v $O
    $C table --methods flow ddpm_v --k 1,2,5,10,20,50,100 $O
    $C table --methods flow ddpm_v --k 10,100 --replan-every 1 --kind test_replan1 $O
    $C valtable --methods flow ddpm_v ddpm_eps flow_ddpm_t v_ot --k "${K_VAL:-10}" $O
    ;;
  compare_grid)  # the flows' samplers on the 200-step cosine DDPM's knots at equal SNR: DDPM-v's sampler, the flow's net
    C="$PY tools/rl_compare.py --methods ${METHODS:-flow flow_ddpm_t} --seeds ${SEEDS:-0 1 2} --step ${STEP:-16000}"
    $C validate --k "${K_VAL:-10}" --time-grid snr-cosine:200
    $C valtable --k "${K_VAL:-10}" --time-grid snr-cosine:200
    ;;
  compare_valtable)  # the validation sweep of every method as a markdown table (results/rl/compare/val_table_K10_seeds012.md)
    $PY tools/rl_compare.py --methods ${METHODS:-flow ddpm_v ddpm_eps flow_ddpm_t v_ot} --seeds ${SEEDS:-0 1 2} \
      --step ${STEP:-16000} valtable --k "${K_VAL:-10}"
    ;;
  compare_curves)
    C="$PY tools/rl_compare.py --methods flow ddpm_v --seeds ${SEEDS:-0 1 2} --step ${STEP:-16000}"
    $C curves --k 10,100 --steps 2000,4000,8000,16000
    ;;
  walker)
    [ -f data/d4rl/walker2d-medium-s0.hdf5 ] || $PY tools/make_d4rl_dataset.py --env Walker2d-v5 --kind medium --seed 0 \
      --transitions 200000 --out data/d4rl/walker2d-medium-s0.hdf5
    for m in flow diffusion_v; do
      d=runs/d4rl/walker2d_medium_${m}_cpu
      ls "$d"/checkpoints/*-step=16000.ckpt >/dev/null 2>&1 || \
        GF_NUM_THREADS=${GF_NUM_THREADS:-1} $GF fit -c configs/d4rl/walker2d_medium_${m}_cpu.yaml --trainer.max_steps 16000
    done
    # the hopper comparison's chosen settings (results/rl/compare/selected.json), on walker2d's test episodes
    $PY tools/rl_compare.py walker
    ;;
  *) echo "usage: $0 data|train|seeds|guidance|steps|ddimeps|speed|plan|rtgnoise|diffusion_v|compare_train|compare|compare_tables|compare_grid|compare_valtable|compare_curves|walker" >&2; exit 2 ;;
esac
