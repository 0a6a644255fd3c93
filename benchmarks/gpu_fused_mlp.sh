#!/usr/bin/env bash
# The fused MLP kernels on one GPU (issue 6): the MLP's passes alone, then the time to 30 dB of
# picawarp occupancy with torch's layers, with the density kernel, and with the training kernels
# too, against the seed's pure-torch pipeline; all in one run, on one card.
#
#   benchmarks/gpu_fused_mlp.sh DATA OUT_DIR [SEED...]
#
# DATA: a make_dataset render at 400x400 with 100 training views (see gpu_time_to_psnr.sh).
# Writes OUT_DIR/mlp_step.json and OUT_DIR/t30_{layers,density,fused,torch}_seedS.json.
set -uo pipefail
data=$1
out=$2
shift 2
seeds=${*:-0 1}
mkdir -p "$out"
python3 benchmarks/mlp_step.py --batches 262144 --precisions bf16 --variants fused kernel mlp \
    --kernel-blocks 64x128 32x128 --out "$out/mlp_step.json"
t30="python3 benchmarks/train_speed.py --device cuda --data $data --psnr 30 --eval-every 0.25 --eval-views 5 --steps 10"
for seed in $seeds; do
    $t30 --pipelines occupancy --budget 15 --seed "$seed" --out "$out/t30_layers_seed$seed.json"
    $t30 --pipelines occupancy --budget 15 --seed "$seed" --density-kernel on --out "$out/t30_density_seed$seed.json"
    $t30 --pipelines occupancy --budget 15 --seed "$seed" --density-kernel on --fused-mlp on --out "$out/t30_fused_seed$seed.json"
    $t30 --pipelines torch --rays 1024 --samples 64 --budget 40 --eval-every 1 --seed "$seed" --out "$out/t30_torch_seed$seed.json"
done
python3 benchmarks/occupancy_profile.py --device cuda --data "$data" --steps 300 --every 100 \
    --trace-steps 20 --density-kernel on --fused-mlp on --out "$out/profile_fused.json"
