#!/usr/bin/env bash
# The MNIST-5k results table (issue: image task). Run after training the three configs:
#   for m in fmot fmcs ddpm; do .venv/bin/gf fit -c configs/mnist_$m.yaml; done
#   bash tools/mnist_results.sh sweep      # domain FD + class agreement, w in {1,1.5,2,3} x NFE in {10,20,50}
#   bash tools/mnist_results.sh fid        # Inception FID (1,000 samples) for the headline cells (NFE 20)
# Writes results/mnist_sweep.{csv,json} (+ _fd_vs_w.png, _pareto.png) and results/mnist_fid.{csv,json}.
# --resume keeps cells already computed (delete the .json files to recompute everything).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONWARNINGS=ignore
GF=.venv/bin/gf
CLF=results/classifiers/mnist5k_cnn.pt
[ -f "$CLF" ] || .venv/bin/python tools/train_classifier.py --data mnist --out "$CLF"
FLOWS=runs/mnist_fmot/checkpoints,runs/mnist_fmcs/checkpoints
DDPM=runs/mnist_ddpm/checkpoints@ddim+ddpm
case "${1:-sweep}" in
  sweep)
    $GF evaluate --task image --ckpt "$FLOWS,$DDPM" --solver midpoint --guidance 1,1.5,2,3 \
      --nfe 10,20,50 --num-samples "${NUM_SAMPLES:-500}" --metrics fd,agreement --classifier "$CLF" \
      --out results/mnist_sweep --resume
    ;;
  fid)
    $GF evaluate --task image --ckpt "runs/mnist_fmot/checkpoints,${DDPM%+ddpm},runs/mnist_fmcs/checkpoints" \
      --solver midpoint --guidance "${FID_GUIDANCE:-1,1.25,1.5}" \
      --nfe "${FID_NFE:-20}" --num-samples 1000 --metrics fid,fd,agreement --classifier "$CLF" \
      --out results/mnist_fid --resume
    ;;
  *) echo "usage: $0 sweep|fid" >&2; exit 2 ;;
esac
