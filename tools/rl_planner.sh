#!/usr/bin/env bash
# The planner study of results/notes/rl.md "Why the flow falls, output and loss, 5 seeds" (issue 35), hopper-medium
# made here (bash tools/rl_results.sh data), 8,000 training steps (the shipped CPU configs' length):
#   METHODS="v_ot ddpm_v" SEEDS="0 1 2 3 4" bash tools/rl_planner.sh train   # runs/d4rl/planner/<method>_s<seed>
#   bash tools/rl_planner.sh validate   # each checkpoint's own sweep on validation episodes (--seed 1, 10 episodes)
#   bash tools/rl_planner.sh select     # per checkpoint: the best (sampler, w, T) on its validation rows (gf select)
#   bash tools/rl_planner.sh test       # the chosen setting of every checkpoint on the test episodes (--seed 0, 20);
#                                       # meanflow: its best w at each number of jumps (1 and 2 NFE)
#   bash tools/rl_planner.sh replan1    # the same checkpoints replanning every env step (the paper's loop), validated
#                                       # at K = 5, 10 (ddpm_v: 10) with the K = 10 sweep's w around its choice
#                                       # (rows in val/<m>_r1_s<seed>)
#   bash tools/rl_planner.sh autoguide  # autoguidance (guide: the run's step-GUIDE_STEP checkpoint), validated and
#                                       # its best cell tested like the CFG cells (rows in val|test/<m>_auto_s<seed>)
#   bash tools/rl_planner.sh falls      # the fall analysis (tools/rl_falls.py) of each method's seed-0 choice
#   bash tools/rl_planner.sh tables     # the output/loss table, the per-seed table, the one-step table (onestep_s0)
# The methods (one training objective each; same net, data, horizon, batch and steps):
#   flow     velocity on FM-OT (the paper's; configs/d4rl/hopper_medium_flow_cpu.yaml)
#   flow_cs  velocity on FM-CS (the cosine path)
#   x1_ot    data prediction on FM-OT, MSE to x1, the velocity derived on the path
#   x1_cs    data prediction on FM-CS
#   v_ot     v-prediction on FM-OT, MSE to v = alpha x0 - sigma x1, the velocity derived on the path
#   ddpm_v   Decision Diffuser's baseline with v-prediction (200-knot cosine DDPM)
#   meanflow the one-step planner (issue 36): MeanFlow's average velocity on FM-OT, 1-2 jumps per plan
#            (configs/d4rl/hopper_medium_meanflow_cpu.yaml; its JVP makes a step ~2x a flow step)
#   (v on FM-CS is not a separate method: there v = -(2 / pi) u, the velocity up to a constant scale)
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
GF=.venv/bin/gf
PY=.venv/bin/python
STEPS=${STEPS:-8000}
DATA=${DATA:-data/d4rl/hopper-medium-s0.hdf5}
ROOT=${ROOT:-runs/d4rl/planner}
OUT=${OUT:-results/rl/planner}
# REUSE_OTHER_CODE=1: --resume keeps rows written by other code (gf's --reuse-other-code; e.g. after a commit that
# does not touch the planners, checked by recomputing a cell)
RE=(); [ -n "${REUSE_OTHER_CODE:-}" ] && RE=(--reuse-other-code)
OT='{"class_path":"gf.paths.CondOTScheduler"}'
CS='{"class_path":"gf.paths.CosineScheduler"}'
run() { echo "$ROOT/$1_s$2"; }
ckpt() {  # the run's checkpoint at STEPS (not last.ckpt, which a run still training rewrites)
  local f; f=$(ls "$(run "$1" "$2")"/checkpoints/*-step=$STEPS.ckpt 2>/dev/null | head -1); echo "${f:-$(run "$1" "$2")/checkpoints/missing-step=$STEPS.ckpt}"; }
train_args() {  # config and overrides of a method
  case "$1" in
    flow) echo "configs/d4rl/hopper_medium_flow_cpu.yaml" ;;
    flow_cs) echo "configs/d4rl/hopper_medium_flow_cpu.yaml --model.init_args.scheduler $CS" ;;
    x1_ot) echo "configs/d4rl/hopper_medium_diffusion_v_cpu.yaml --model.init_args.prediction x1 --model.init_args.scheduler $OT" ;;
    x1_cs) echo "configs/d4rl/hopper_medium_diffusion_v_cpu.yaml --model.init_args.prediction x1 --model.init_args.scheduler $CS" ;;
    v_ot) echo "configs/d4rl/hopper_medium_diffusion_v_cpu.yaml --model.init_args.scheduler $OT" ;;
    ddpm_v) echo "configs/d4rl/hopper_medium_diffusion_v_cpu.yaml" ;;
    meanflow) echo "configs/d4rl/hopper_medium_meanflow_cpu.yaml" ;;
    *) echo "unknown method '$1' (flow flow_cs x1_ot x1_cs v_ot ddpm_v meanflow)" >&2; return 2 ;;
  esac
}
case "${1:-}" in
  train)
    for s in ${SEEDS:-0}; do
      for m in ${METHODS:-flow v_ot ddpm_v}; do
        d=$(run "$m" "$s")
        ls "$d"/checkpoints/*-step=$STEPS.ckpt >/dev/null 2>&1 && continue
        read -r -a args <<<"$(train_args "$m")"
        extra=()
        [ -f "$d/checkpoints/last.ckpt" ] && extra+=(--ckpt_path last)
        GF_NUM_THREADS=${GF_NUM_THREADS:-1} $GF fit -c "${args[@]}" --data.init_args.path "$DATA" \
          --seed_everything "$s" --trainer.default_root_dir "$d" --trainer.max_steps "$STEPS" "${extra[@]}"
      done
    done
    ;;
  validate)  # each run's own sweep on the validation episodes (--seed 1, 10 episodes)
    for s in ${SEEDS:-0}; do
      for m in ${METHODS:-flow v_ot ddpm_v}; do
        c=$(ckpt "$m" "$s"); [ -f "$c" ] || { echo "skip $m s$s: no $c" >&2; continue; }
        V=(--ckpt "$c" --seed 1 --episodes "${EPV:-10}" --replan-every 4 --rtg 0.8 --noise-std 1.0 --out "$OUT/val/${m}_s$s" --resume "${RE[@]}")
        case "$m" in
          ddpm_v)  # Decision Diffuser's sampler; its K = 100 test takes the (w, T) chosen here at K = 10
            GF_NUM_THREADS=1 $GF evaluate --task rl "${V[@]}" --solver ddpm --steps 10 --guidance 1.0,1.5,2.0 \
              --temperature 0.25,0.5 ;;
          meanflow)  # the one-step planner (issue 36): 1 and 2 jumps per plan, and 2 jumps with noise between
            # them (meanflow_ancestral: jump to the data, re-noise at T; 1 step of it is 1 jump)
            GF_NUM_THREADS=1 $GF evaluate --task rl "${V[@]}" --solver meanflow --steps 1,2 \
              --guidance 1.0,1.5,2.0,2.5,3.0
            GF_NUM_THREADS=1 $GF evaluate --task rl "${V[@]}" --solver meanflow_ancestral --steps 2 \
              --guidance 1.5,2.0,2.5,3.0 --temperature "${MF_TS:-0.25,0.5,1.0}" ;;
          *)
            det=euler; [ "$m" = flow ] || [ "$m" = flow_cs ] || det=ddim
            # the stochastic path sampler at K = 5 and 10 (its T = 0.25: lower T was better at every w on every
            # method in results/rl/compare); the deterministic one at K = 10 on seed 0 (the output/loss table)
            GF_NUM_THREADS=1 $GF evaluate --task rl "${V[@]}" --solver ancestral --steps "${KS:-5,10}" \
              --guidance 1.0,1.5,2.0,2.5,3.0 --temperature 0.25
            if [ "$s" = 0 ]; then
              GF_NUM_THREADS=1 $GF evaluate --task rl "${V[@]}" --solver $det --steps 10 --guidance 1.0,1.5,2.0,2.5,3.0
            fi ;;
        esac
      done
    done
    ;;
  select)  # per run: the best cell of its own validation rows (gf select); printed as solver steps guidance temperature
    for s in ${SEEDS:-0}; do
      for m in ${METHODS:-flow v_ot ddpm_v}; do
        [ -f "$OUT/val/${m}_s$s.json" ] || continue
        echo "$m s$s: $($GF select --val "$OUT/val/${m}_s$s" --metric normalized_return_mean --maximize \
          --print solver,steps,guidance,temperature)"
      done
    done
    ;;
  test)  # the chosen setting of every run on the test episodes (--seed 0, 20 episodes); DDPM-v at K = 10 and 100
    for s in ${SEEDS:-0}; do
      for m in ${METHODS:-flow v_ot ddpm_v}; do
        [ -f "$OUT/val/${m}_s$s.json" ] || continue
        if [ "$m" = meanflow ]; then  # the one-step planner: its best sampler, w (and T) at each number of jumps
          $GF select --val "$OUT/val/${m}_s$s" --metric normalized_return_mean --maximize --group-by steps \
            --print steps,solver,guidance,temperature | while read -r steps solver w temp; do
            T=(); [ "$temp" = None ] || [ "$temp" = "" ] || [ "$temp" = - ] || T=(--temperature "$temp")
            GF_NUM_THREADS=1 $GF evaluate --task rl --ckpt "$(ckpt "$m" "$s")" --seed 0 --episodes "${EPT:-20}" \
              --replan-every 4 --rtg 0.8 --noise-std 1.0 --solver "$solver" --steps "$steps" --guidance "$w" \
              "${T[@]}" --out "$OUT/test/${m}_s$s" --resume "${RE[@]}"
          done
          continue
        fi
        read -r solver steps w temp <<<"$($GF select --val "$OUT/val/${m}_s$s" --metric normalized_return_mean \
          --maximize --print solver,steps,guidance,temperature)"
        T=(); [ "$temp" = None ] || [ "$temp" = "" ] || [ "$temp" = - ] || T=(--temperature "$temp")
        ks=$steps; [ "$m" = ddpm_v ] && ks=$steps,100
        GF_NUM_THREADS=1 $GF evaluate --task rl --ckpt "$(ckpt "$m" "$s")" --seed 0 --episodes "${EPT:-20}" --replan-every 4 \
          --rtg 0.8 --noise-std 1.0 --solver "$solver" --steps "$ks" --guidance "$w" "${T[@]}" \
          --out "$OUT/test/${m}_s$s" --resume "${RE[@]}"
      done
    done
    ;;
  replan1)  # replanning every env step instead of every 4 (validation episodes only)
    for s in ${SEEDS:-0}; do
      for m in ${METHODS:-flow v_ot ddpm_v}; do
        c=$(ckpt "$m" "$s"); [ -f "$c" ] || { echo "skip $m s$s: no $c" >&2; continue; }
        V=(--ckpt "$c" --seed 1 --episodes "${EPV:-10}" --replan-every 1 --rtg 0.8 --noise-std 1.0 --out "$OUT/val/${m}_r1_s$s" --resume "${RE[@]}")
        case "$m" in
          ddpm_v) GF_NUM_THREADS=1 $GF evaluate --task rl "${V[@]}" --solver ddpm --steps 10 --guidance 1.0,1.5,2.0 --temperature 0.25 ;;
          *) GF_NUM_THREADS=1 $GF evaluate --task rl "${V[@]}" --solver ancestral --steps 5,10 --guidance 1.0,1.5,2.0,2.5 --temperature 0.25 ;;
        esac
      done
    done
    ;;
  autoguide)  # the same run's early checkpoint as the guide (Karras et al. 2024), at K = 5 and 10
    for s in ${SEEDS:-0}; do
      for m in ${METHODS:-v_ot}; do
        c=$(ckpt "$m" "$s"); [ -f "$c" ] || { echo "skip $m s$s: no $c" >&2; continue; }
        g=$(ls "$(run "$m" "$s")"/checkpoints/*-step=${GUIDE_STEP:-2000}.ckpt 2>/dev/null | head -1)
        [ -n "$g" ] || { echo "skip $m s$s: no step-${GUIDE_STEP:-2000} guide" >&2; continue; }
        solver=ancestral; [ "$m" = ddpm_v ] && solver=ddpm
        A=(--ckpt "$c" --guide-ckpt "$g" --replan-every 4 --rtg 0.8 --noise-std 1.0 --solver $solver)
        GF_NUM_THREADS=1 $GF evaluate --task rl "${A[@]}" --seed 1 --episodes "${EPV:-10}" --steps 5,10 \
          --guidance 1.5,2.0,3.0 --temperature 0.25 --out "$OUT/val/${m}_auto_s$s" --resume "${RE[@]}"
        read -r steps w temp <<<"$($GF select --val "$OUT/val/${m}_auto_s$s" --metric normalized_return_mean \
          --maximize --print steps,guidance,temperature)"
        GF_NUM_THREADS=1 $GF evaluate --task rl "${A[@]}" --seed 0 --episodes "${EPT:-20}" --steps "$steps" \
          --guidance "$w" --temperature "$temp" --out "$OUT/test/${m}_auto_s$s" --resume "${RE[@]}"
      done
    done
    ;;
  falls)  # why episodes end: each method's seed-0 checkpoint at its own chosen setting, 10 validation episodes
    R=()
    for m in ${METHODS:-flow v_ot ddpm_v}; do
      [ -f "$OUT/val/${m}_s0.json" ] || continue
      read -r solver steps w temp <<<"$($GF select --val "$OUT/val/${m}_s0" --metric normalized_return_mean \
        --maximize --print solver,steps,guidance,temperature)"
      # each at its chosen K (DDPM-v's K = 10: its episodes already run to the time limit there; K = 100 costs 10x)
      [ "$m" = ddpm_v ] && steps=${DDPM_FALLS_K:-$steps}
      set=solver=$solver,steps=$steps,guidance=$w; [ "$temp" = None ] || [ "$temp" = - ] || set=$set,temperature=$temp
      R+=(--run "$m" "$(ckpt "$m" 0)" "$set")
    done
    GF_NUM_THREADS=${GF_NUM_THREADS:-1} $PY tools/rl_falls.py --data "$DATA" --seed 1 --episodes "${EPV:-10}" \
      "${R[@]}" --out "$OUT/falls"
    ;;
  tables)
    $PY tools/rl_planner_table.py outloss --root "$OUT" --methods flow flow_cs x1_ot x1_cs v_ot ddpm_v --seed 0
    $PY tools/rl_planner_table.py seeds --root "$OUT" --flow "${FLOW:-v_ot}" --baseline ddpm_v --seeds ${SEEDS:-0 1 2 3 4}
    for s in ${MF_SEEDS:-0 1}; do  # the one-step planner (issue 36) beside the others, per training seed
      [ -f "$OUT/val/meanflow_s$s.json" ] || continue
      $PY tools/rl_planner_table.py onestep --root "$OUT" --methods flow v_ot v_ot_auto --baseline ddpm_v --seed "$s"
    done
    $PY tools/rl_planner_table.py seeds --root "$OUT" --flow meanflow --baseline ddpm_v --seeds ${MF_SEEDS:-0 1}
    ;;
  *) echo "usage: bash tools/rl_planner.sh train|validate|select|test|replan1|autoguide|falls|tables" >&2; exit 2 ;;
esac
