#!/usr/bin/env bash
# The MNIST-5k results (results/README.md "Images", details in results/notes/image.md). Train first (checkpoints every 500 steps are kept):
#   for m in fmot fmcs ddpm; do .venv/bin/gf fit -c configs/mnist_$m.yaml; done
#   .venv/bin/gf fit -c configs/mnist_ddpm.yaml --model.init_args.prediction v --trainer.default_root_dir runs/mnist_ddpm_v
# (the tables in results/README.md and results/notes/image.md were made with the configs' earlier U-Net: add
#  --model.init_args.net.init_args.num_res_blocks 2 --model.init_args.net.init_args.dropout 0.1 to every fit)
# then
#   bash tools/mnist_results.sh curves     # domain FD + class agreement vs training step, w in {1,2}, NFE 20
#   bash tools/mnist_results.sh ddimeps    # DDPM-eps's DDIM with ADM's convention and unclipped, at step 6k
#   bash tools/mnist_results.sh probe      # the eps per-image-mean (DC) probe of the DDPM checkpoints
#   bash tools/mnist_results.sh crosscheck # diffusers DDPMScheduler/DDIMScheduler around the same U-Net
#   bash tools/mnist_results.sh sweep      # domain FD + agreement, w in {1,1.5,2,3} x NFE in {10,20,50}
#   bash tools/mnist_results.sh schedules  # constant vs interval guidance at NFE 10 and 20
#   bash tools/mnist_results.sh fid        # headline Inception FID: 4,500 samples vs the 4,500 training digits
#   bash tools/mnist_results.sh fidsweep   # sweep-sized FID (1,000 samples vs the 4,500 digits) over w
#   bash tools/mnist_results.sh fidschedules # that FID for constant vs interval guidance at NFE 10 and 20
#   bash tools/mnist_results.sh fidnoise   # FID's spread over 3 seeds of the generated set (one cell; FID_N=1000: sweep size)
#   bash tools/mnist_results.sh samplers   # FID (1,000 samples) of FM-OT's ODE (midpoint) vs stochastic samplers (ancestral,
#                                          # sde at temperature 1), NFE 10 and 20, w = 1 and its best w = 2 (CKPT= picks the checkpoint)
#   bash tools/mnist_results.sh beyond_train  # issue 36: the model, two guides (its step-500 checkpoint; a smaller net) and
#                                          # the MeanFlow model
#   bash tools/mnist_results.sh beyond     # FID (1,000) vs NFE 1-20: CFG, autoguidance, MeanFlow, midpoint/ancestral
#                                          # -> results/image/mnist_beyond*, tools/quality_nfe.py's table and figure
#   VARIANT=res1_nodrop bash tools/mnist_results.sh mainjob  # train a lighter main job (bench/main_job.py's VARIANTS), time
#                                          # it, and score it: domain FD + agreement, w in {1,2}, NFE 20, sample seeds 0-2
# RUNS (default runs) is where the runs live; every table is written after each cell and --resume keeps
# the cells already computed (delete the .json to recompute). Outputs go to results/image/.
set -euo pipefail
shopt -s inherit_errexit  # a failing $(at_step ...) stops the script (checkpoint paths are assigned before use)
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
GF=.venv/bin/gf
PY=.venv/bin/python
RUNS=${RUNS:-runs}
CLF=results/classifiers/mnist5k_cnn.pt
[ -f "$CLF" ] || $PY tools/train_classifier.py --data mnist --out "$CLF"
at_step() {  # the step=N checkpoint of a run (not last.ckpt: a run trained on past N moves last.ckpt with it)
  local f
  f=$(ls "$RUNS/mnist_$1/checkpoints/"*"-step=$2.ckpt" 2>/dev/null | head -n 1 || true)
  [ -n "$f" ] || { echo "mnist_results.sh: no step=$2 checkpoint in $RUNS/mnist_$1/checkpoints (train it first)" >&2; exit 1; }
  echo "$f"
}
# the sweep, schedule and FID tables use each run's checkpoint at STEP (default 2000, the equal budget of the
# README's tables); the curves take every 1,000 steps that exist
final() { at_step "$1" "${STEP:-2000}"; }
method_ckpts() {  # the STEP checkpoints of FID_METHODS, comma-separated; DDPM runs sample with DDIM
  local out="" m
  for m in ${FID_METHODS:-fmot fmcs ddpm ddpm_v}; do
    case $m in ddpm*) out="$out,$(final "$m")@ddim" ;; *) out="$out,$(final "$m")" ;; esac
  done
  echo "${out#,}"
}
steps_ckpts() {  # the step=N checkpoints of a run at STEPS (default every 1,000 to 10,000) that exist, comma-separated
  local run=$1 out="" s f
  for s in ${STEPS:-$(seq -s " " 1000 1000 10000)}; do
    f=$(ls "$RUNS/mnist_$run/checkpoints/"*"-step=$s.ckpt" 2>/dev/null | head -n 1 || true)
    [ -n "$f" ] && out="$out,$f$2"
  done
  echo "${out#,}"
}
case "${1:-sweep}" in
  curves)
    CK="$(steps_ckpts fmot ""),$(steps_ckpts fmcs ""),$(steps_ckpts ddpm @ddim),$(steps_ckpts ddpm_v @ddim)"
    CK=$(echo "$CK" | sed 's/,,*/,/g; s/^,//; s/,$//')
    [ -n "$CK" ] || { echo "mnist_results.sh curves: no step=N checkpoints in $RUNS/mnist_*/checkpoints" >&2; exit 1; }
    $GF evaluate --task image --ckpt "$CK" --solver midpoint --guidance 1,2 --nfe 20 \
      --num-samples "${NUM_SAMPLES:-500}" --metrics fd,agreement --classifier "$CLF" \
      --out results/image/mnist_curves --resume
    $PY tools/plot_curves.py --rows results/image/mnist_curves.json --metric fd agreement --log \
      --out results/image/mnist_curves.png
    ;;
  ddimeps)
    # DDPM-eps's DDIM at STEPS (default 6000) with ADM's convention (from_x1, the default) and with no clipping of
    # x1_hat (where the two conventions agree); the curves have both raw (the default before) and from_x1
    CK=$(STEPS=${STEPS:-6000} steps_ckpts ddpm @ddim)
    [ -n "$CK" ] || { echo "mnist_results.sh ddimeps: no DDPM checkpoint at steps ${STEPS:-6000}" >&2; exit 1; }
    for opt in "--ddim-eps from_x1" "--clip-x1 none"; do
      $GF evaluate --task image --ckpt "$CK" $opt --guidance 1,2 --nfe 20 --num-samples "${NUM_SAMPLES:-500}" \
        --metrics fd,agreement --classifier "$CLF" --out results/image/mnist_ddim_eps --resume
    done
    ;;
  probe)
    CK=$(STEPS=${STEPS:-1000 2000} steps_ckpts ddpm "")
    $PY bench/eps_dc_probe.py --ckpt "$CK" --out results/image/eps_dc_probe
    ;;
  crosscheck)
    S=${XSTEPS:-1000}
    CK=$(at_step ddpm "$S")
    $PY bench/diffusers_crosscheck.py --steps "$S" --gf-ckpt "$CK" \
      --out results/image/diffusers_crosscheck
    ;;
  sweep)
    A=$(final fmot) B=$(final fmcs) C=$(final ddpm)
    $GF evaluate --task image --ckpt "$A,$B,$C@ddim+ddpm" --solver midpoint \
      --guidance 1,1.5,2,3 --nfe 10,20,50 --num-samples "${NUM_SAMPLES:-500}" --metrics fd,agreement \
      --classifier "$CLF" --out results/image/mnist_sweep --resume
    ;;
  schedules)
    A=$(final fmot) B=$(final ddpm_v)
    $GF evaluate --task image --ckpt "$A,$B@ddim" --solver midpoint \
      --guidance "${SCHEDULES:-1,1.5,2,3,interval:2:0.2:0.8,interval:3:0.2:0.8}" \
      --nfe 10,20 --num-samples "${NUM_SAMPLES:-500}" --metrics fd,agreement --classifier "$CLF" \
      --out results/image/mnist_schedules --resume
    ;;
  fid)
    # one evaluate call per weight, so that --resume keeps each (checkpoint, w) cell on its own; sampled in
    # FID_PRECISION (default bf16: the same domain FD as fp32 here, bench/README.md "The main job")
    CK=$(method_ckpts)
    for w in ${FID_GUIDANCE:-1 1.5}; do
      $GF evaluate --task image --ckpt "$CK" --solver midpoint --guidance "$w" --nfe 20 --num-samples 4500 \
        --ref-num 4500 --metrics fid,fd,agreement --classifier "$CLF" --precision "${FID_PRECISION:-bf16}" \
        --out results/image/mnist_fid4500 --resume
    done
    ;;
  fidsweep)
    # the sweep-sized FID (1,000 samples, labelled so in every row) over w, to pick each method's best w
    CK=$(method_ckpts)
    for w in ${FID_GUIDANCE:-1 1.5 2}; do
      $GF evaluate --task image --ckpt "$CK" --solver midpoint --guidance "$w" --nfe 20 --num-samples 1000 \
        --ref-num 4500 --metrics fid,fd,agreement --classifier "$CLF" --precision "${FID_PRECISION:-bf16}" \
        --out results/image/mnist_fid1000 --resume
    done
    ;;
  fidschedules)
    # Inception FID of constant vs interval guidance at NFE 10 and 20 (1,000 samples vs the 4,500 digits, in the
    # sweep table): one call per weight, so the cells fidsweep already made are kept
    CK=$(FID_METHODS=${FID_METHODS:-fmot} method_ckpts)
    for w in ${SCHEDULES:-1 1.5 2 interval:2:0.2:0.8 interval:3:0.2:0.8}; do
      $GF evaluate --task image --ckpt "$CK" --solver midpoint --guidance "$w" --nfe 10,20 --num-samples 1000 \
        --ref-num 4500 --metrics fid,fd,agreement --classifier "$CLF" --precision "${FID_PRECISION:-bf16}" \
        --out results/image/mnist_fid1000 --resume
    done
    ;;
  fidnoise)
    # FID's sampling noise: seeds 0-2 of the generated set at one headline cell (seed 0 is the headline row);
    # FID_N=1000 does it for the sweep-sized FID (rows in its table)
    m=${FID_METHOD:-fmot}
    n=${FID_N:-4500}
    case $m in ddpm*) sv=ddim ;; *) sv=midpoint ;; esac
    CK=$(final "$m")
    for seed in 0 1 2; do
      $GF evaluate --task image --ckpt "$CK" --solver "$sv" --guidance "${FID_W:-1}" --nfe 20 \
        --num-samples "$n" --ref-num 4500 --metrics fid,fd,agreement --classifier "$CLF" --seed "$seed" \
        --precision "${FID_PRECISION:-bf16}" --out "results/image/mnist_fid$n" --resume
    done
    ;;
  samplers)
    CK=${CKPT:-$(final fmot)}
    $GF evaluate --task image --ckpt "$CK" --solver midpoint,ancestral,sde --guidance 1,2 --nfe 10,20 \
      --num-samples 1000 --ref-num 4500 --metrics fid,fd,agreement --classifier "$CLF" \
      --precision "${FID_PRECISION:-bf16}" --out results/image/mnist_fid1000_samplers --resume
    ;;
  mainjob)
    # the main job with one of bench/main_job.py's U-Net VARIANTS (res1_nodrop is the shipped net, res2_drop the
    # results tables' one): gf fit's wall time goes to runs/mnist_fmot_$VARIANT/fit_seconds.txt, the score to
    # results/image/mnist_mainjob
    v=${VARIANT:?set VARIANT, e.g. VARIANT=res1_nodrop (bench/main_job.py VARIANTS)}
    d=$RUNS/mnist_fmot_$v
    mapfile -t over < <($PY -c "import sys; sys.path.insert(0, '.'); from bench.main_job import VARIANTS
if '$v' not in VARIANTS: sys.exit(f'mnist_results.sh mainjob: unknown VARIANT $v; choose from {\", \".join(VARIANTS)}')
for k, x in VARIANTS['$v'].items(): print(f'--model.init_args.net.init_args.{k}'); print(x)")
    [ ${#over[@]} -gt 0 ] || exit 1
    if ! ls "$d"/checkpoints/*-step=2000.ckpt >/dev/null 2>&1; then
      t0=$(date +%s)
      $GF fit -c configs/mnist_fmot.yaml --trainer.default_root_dir "$d" "${over[@]}"
      echo $(( $(date +%s) - t0 )) > "$d/fit_seconds.txt"
    fi
    for seed in 0 1 2; do
      $GF evaluate --task image --ckpt "$(ls "$d"/checkpoints/*-step=2000.ckpt | head -n 1)" --solver midpoint \
        --guidance 1,2 --nfe 20 --num-samples 500 --metrics fd,agreement --classifier "$CLF" --seed "$seed" \
        --out results/image/mnist_mainjob --resume
    done
    ;;
  beyond_train)
    # issue 36 (autoguidance and one-step flows): the model (mnist_fmot, the shipped net, 2,000 steps; its step-500
    # checkpoint is one guide), a smaller guide (half the channels, 1,000 steps: Karras et al.'s smaller and
    # shorter-trained guide) and the MeanFlow model (configs/mnist_meanflow.yaml, 2,000 steps)
    ls "$RUNS"/mnist_fmot/checkpoints/*-step=2000.ckpt >/dev/null 2>&1 || \
      $GF fit -c configs/mnist_fmot.yaml --trainer.default_root_dir "$RUNS/mnist_fmot"
    ls "$RUNS"/mnist_fmot_guide_small/checkpoints/*-step=1000.ckpt >/dev/null 2>&1 || \
      $GF fit -c configs/mnist_fmot.yaml --trainer.default_root_dir "$RUNS/mnist_fmot_guide_small" \
        --trainer.max_steps 1000 --model.init_args.net.init_args.model_channels 8 \
        --model.init_args.net.init_args.num_head_channels 16
    ls "$RUNS"/mnist_meanflow/checkpoints/*-step=2000.ckpt >/dev/null 2>&1 || \
      $GF fit -c configs/mnist_meanflow.yaml --trainer.default_root_dir "$RUNS/mnist_meanflow"
    ;;
  beyond)
    # the quality-vs-NFE table of issue 36: sweep-sized FID (1,000 samples vs the 4,500 digits; BEYOND_N) of
    #   CFG (midpoint at NFE 2-20, ancestral T = 1 at NFE 1-20) over w,
    #   autoguidance with each guide (the run's step-500 checkpoint; the small net) over w,
    #   MeanFlow at 1, 2, 4 jumps (and Euler 10, 20 on its instantaneous velocity) over w;
    # each method's best w per NFE is picked from these rows (tools/quality_nfe.py), the figure and table with it
    n=${BEYOND_N:-1000}
    M=$(at_step fmot 2000)
    G1=$(at_step fmot 500)  # the guides, assigned before use (a failed $(...) in a for list would not stop the script)
    G2=$(at_step fmot_guide_small 1000)
    MF=$(at_step meanflow 2000)
    A=(--num-samples "$n" --ref-num 4500 --metrics fid,fd,agreement --classifier "$CLF"
       --precision "${FID_PRECISION:-bf16}" --out results/image/mnist_beyond --resume)
    # the cells in the order of the goals (a stopped run resumes where it was): MeanFlow's jumps, CFG midpoint,
    # autoguidance midpoint, then the ancestral sampler's and MeanFlow's Euler cells
    $GF evaluate --task image --ckpt "$MF" --solver meanflow --steps 1,2,4 --guidance 1,1.5,2 "${A[@]}"
    $GF evaluate --task image --ckpt "$M" --solver midpoint --nfe 2,4,10,20 --guidance 1,1.5,2,3 "${A[@]}"
    for g in "$G1" "$G2"; do
      $GF evaluate --task image --ckpt "$M" --guide-ckpt "$g" --solver midpoint --nfe 2,4,10,20 --guidance 1.5,2,3 "${A[@]}"
    done
    $GF evaluate --task image --ckpt "$M" --solver ancestral --temperature 1 --nfe 1,2,4,10,20 --guidance 1,1.5,2,3 "${A[@]}"
    for g in "$G1" "$G2"; do
      $GF evaluate --task image --ckpt "$M" --guide-ckpt "$g" --solver ancestral --temperature 1 --nfe 1,2,4,10,20 \
        --guidance 1.5,2,3 "${A[@]}"
    done
    $GF evaluate --task image --ckpt "$MF" --solver euler --steps 10,20 --guidance 1,1.5,2 "${A[@]}"
    $PY tools/quality_nfe.py --rows results/image/mnist_beyond.json --metric fid --minimize \
      --name mnist_fmot/=FM-OT --name "step=500=its step-500" --name "guide_small=half-width net" \
      --name mnist_meanflow=MeanFlow --out results/image/mnist_beyond_best
    ;;
  *) echo "usage: $0 curves|ddimeps|probe|crosscheck|sweep|schedules|fid|fidsweep|fidschedules|fidnoise|samplers|mainjob|beyond_train|beyond" >&2; exit 2 ;;
esac
