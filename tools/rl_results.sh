#!/usr/bin/env bash
# The offline-RL results (README "Offline RL"), on hopper data made here, with the CPU configs.
#   bash tools/rl_results.sh data        # hopper medium + medium-replay (PPO 200k steps, 200k transitions; ~6 min)
#   bash tools/rl_results.sh train       # flow + diffusion on hopper-medium, flow on hopper-medium-replay (seed 0)
#   SEED=1 bash tools/rl_results.sh train   # another training seed (runs/d4rl/*_s1)
#   bash tools/rl_results.sh guidance    # normalized return vs w in 1..3 (tab:guidance_rl), next to the data's
#   bash tools/rl_results.sh steps       # return vs K for flow euler/midpoint and DDPM/DDIM (fig:locomotion_diffusion_step_comparison)
#   bash tools/rl_results.sh speed       # ms per plan vs K at batch 20 and the speedup at equal return (fig:locomotion_time_comparison)
#   bash tools/rl_results.sh plan        # the plan figure (fig:hopper_traj)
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
    for cfg in hopper_medium_flow hopper_medium_diffusion hopper_medium_replay_flow; do
      [ -f "$(run $cfg)/checkpoints/last.ckpt" ] && continue
      $GF fit -c configs/d4rl/${cfg}_cpu.yaml --seed_everything "$SEED" --trainer.default_root_dir "$(run $cfg)"
    done
    ;;
  guidance)
    for ds in medium medium_replay; do
      $GF evaluate --task rl --ckpt "$(run hopper_${ds}_flow)" --episodes "$EP" --rtg 0.8 \
        --guidance 1.0,1.5,2.0,2.5,3.0 --steps 10 --solver euler --noise-std 1.0 \
        --out results/rl/hopper_${ds}_guidance$SUF --resume
    done
    ;;
  steps)
    K=${K:-1,2,5,10,20,50,100,200}
    R=${STEPS_REPLAN:-4}
    $GF evaluate --task rl --ckpt "$(run hopper_medium_flow)" --episodes "$EP" --rtg 0.8 --guidance "${W_FLOW:-1.5}" \
      --steps "$K" --solver euler,midpoint --noise-std 1.0 --replan-every "$R" \
      --out results/rl/hopper_medium_steps$SUF --resume
    $GF evaluate --task rl --ckpt "$(run hopper_medium_diffusion)" --episodes "$EP" --rtg 0.8 --guidance "${W_DIFF:-2.0}" \
      --steps "$K" --solver ddpm,ddim --temperature 0.5 --noise-std 1.0 --replan-every "$R" \
      --out results/rl/hopper_medium_steps$SUF --resume
    ;;
  speed)
    $PY bench/plan_speed.py --batch 20 --returns results/rl/hopper_medium_steps$SUF.json --out bench/results/plan_speed
    ;;
  plan)
    $PY tools/plot_plan.py --ckpt "$(run hopper_medium_flow)" --data data/d4rl/hopper-medium-s0.hdf5 \
      --rtg 0.8 --guidance 3.0 --out results/rl/hopper_plan.png
    ;;
  *) echo "usage: $0 data|train|guidance|steps|speed|plan" >&2; exit 2 ;;
esac
