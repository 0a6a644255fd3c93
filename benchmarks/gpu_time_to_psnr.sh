#!/usr/bin/env bash
# Time to 30 dB on one GPU (issue 6): picawarp occupancy against the seed's pure-torch stratified
# pipeline, on a make_dataset render of MESH (or "builtin") at 400x400 with 100 training views.
#
#   benchmarks/gpu_time_to_psnr.sh MESH OUT_DIR [OCCUPANCY_BUDGET_S] [TORCH_BUDGET_S] [EVAL_EVERY_S] [SEED]
#
# Both pipelines run with the trainer's CUDA defaults (occupancy: 2^18 samples a batch, lr 6e-3,
# CUDA graphs; seed torch: 1024 rays x 64 samples, lr 2e-3). Each learning-rate schedule
# follows its budget. Writes OUT_DIR/time_to_30db_NAME.json (curves, seconds to 30 dB, card).
set -euo pipefail
mesh=$1
out=$2
occ_budget=${3:-30}
torch_budget=${4:-120}
eval_every=${5:-1}
seed=${6:-0}
name=$(basename "$mesh" | cut -d. -f1)
data=${TMPDIR:-/tmp}/picawarp_${name}_400
if [ ! -f "$data/transforms_train.json" ]; then
    python3 -m picawarp.make_dataset "$mesh" "$data" --res 400 --views 100 --quiet --overwrite
fi
mkdir -p "$out"
python3 benchmarks/train_speed.py --device cuda --data "$data" --pipelines occupancy torch \
    --rays 1024 --samples 64 --psnr 30 --budget "$occ_budget" "$torch_budget" \
    --eval-every "$eval_every" --eval-views 5 --steps 30 --warmup 100 --seed "$seed" --out "$out/time_to_30db_${name}_seed$seed.json"
