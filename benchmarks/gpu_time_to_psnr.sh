#!/usr/bin/env bash
# Time to 30 dB on one GPU (issue 6), the protocol of docs/benchmarks.md since 2026-12-14: a
# make_dataset render of MESH at 400x400 with 100 training views, 5 test views evaluated every
# 0.25 s of training (the seed's pipeline every 1 s), evaluation not counted.
#
#   benchmarks/gpu_time_to_psnr.sh MESH OUT_DIR [SEEDS] [OPTIONS...]
#
# For each seed (default "0 1"), each in its own process: picawarp occupancy with the trainer's
# defaults (15 s budget), the same with --compile 1 (compiled in train_speed's warm-up, outside
# the timed run), and the seed's pure-torch pipeline (1024 rays x 64 stratified samples, 40 s
# budget). OPTIONS go to the occupancy runs (e.g. --early-stop 1e-4). Writes OUT_DIR/NAME_SEED.json
# and .txt for each run and packs them all into OUT_DIR.tgz (a GPU machine may hand back only a
# few files). Runs before 2026-12-15 used this script's earlier form (commit d267668), whose
# arguments were MESH OUT_DIR [OCCUPANCY_BUDGET_S] [TORCH_BUDGET_S] [EVAL_EVERY_S] [SEED].
set -uo pipefail
mesh=$1
out=$2
seeds=${3:-0 1}
shift $(( $# < 3 ? $# : 3 ))
name=$(basename "$mesh" | cut -d. -f1)
data=${TMPDIR:-/tmp}/picawarp_${name}_400
if [ ! -f "$data/transforms_train.json" ]; then
    python3 -m picawarp.make_dataset "$mesh" "$data" --res 400 --views 100 --quiet --overwrite || exit 1
fi
mkdir -p "$out"
speed="python3 benchmarks/train_speed.py --device cuda --data $data --psnr 30 --eval-views 5 --steps 10"
run() {  # NAME SEED ARGS...: one run, its JSON and printed output kept, the pack refreshed
    local run_name=$1_$2 seed=$2
    shift 2
    $speed --seed "$seed" --out "$out/$run_name.json" "$@" > "$out/$run_name.txt" 2>&1
    echo "$run_name: $(grep -E '^(occupancy|torch) ' "$out/$run_name.txt" | tail -1)"
    tar -czf "$out.tgz" -C "$(dirname "$out")" "$(basename "$out")"
}
for seed in $seeds; do
    run occupancy "$seed" --pipelines occupancy --budget 15 --eval-every 0.25 "$@"
    run occupancy_compiled "$seed" --pipelines occupancy --budget 15 --eval-every 0.25 --compile 1 "$@"
    run seed_torch "$seed" --pipelines torch --rays 1024 --samples 64 --budget 40 --eval-every 1
done
