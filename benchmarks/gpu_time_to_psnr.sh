#!/usr/bin/env bash
# Time to 30 dB on one GPU, the protocol of docs/benchmarks.md: a make_dataset render
# of MESH at 400x400 with 100 training views, 5 test views, evaluation not counted.
#
#   [OPTS_<name>="..."] benchmarks/gpu_time_to_psnr.sh MESH OUT_DIR JOB...
#
# Each JOB runs in its own process, in the order given:
#   occ_S       picawarp occupancy, the trainer's defaults (the MLP field), seed S (budget 15 s;
#               evaluated every 0.1 s from 1.2 s of training on)
#   hash_S      the same with the hash field (budget 15 s; evaluated every 0.05 s from 0.2 s on)
#   <name>_S    the same with the options in the environment variable OPTS_<name>, e.g.
#               OPTS_p0="--early-stop-prefix 0" ... p0_0 p0_1 (later options win, so
#               OPTS_b4="--budget 4" shortens the budget and the schedule that follows it;
#               OPTS_gs="--early-stop-from grid" ... gs_0 stops rays by the grid, no density pass)
#   torch<name>_S  the seed's pipeline with OPTS_torch<name>, e.g. OPTS_torch20="--budget 20"
#   torch_S     the seed's pure-torch pipeline (1024 rays x 64 stratified samples, fp32,
#               budget 40 s; evaluated every 0.25 s from 12 s on: train_speed flags a run that
#               is already past the PSNR at its first evaluation)
#   profile     benchmarks/occupancy_profile.py, 400 steps (phases, and a kernel trace)
#   profilehash the same with the hash field
#   hashkernels benchmarks/hash_encoding_speed.py, the hash encoding's kernels alone
#   mlp         benchmarks/mlp_step.py, the fused MLP passes at 2^18 samples, bf16, with torch's
#               encoding and with the Warp kernel's, and with the skip's concatenation
#   tests       the CUDA tests
# Each job writes OUT_DIR/JOB.txt (its output) and, for the training runs, OUT_DIR/JOB.json;
# OUT_DIR/jobs.txt gets a line a job, and OUT_DIR.tgz is repacked after each job, so that a
# run stopped early keeps the jobs it finished in one file.
# Runs before 2026-12-18 used earlier forms of this script: MESH OUT_DIR [SEEDS] [OPTIONS...]
# at commit 33daf27, and MESH OUT_DIR [OCCUPANCY_BUDGET_S] [TORCH_BUDGET_S] [EVAL_EVERY_S]
# [SEED] at commit d267668.
set -uo pipefail
if [ $# -lt 3 ]; then
    echo "usage: [OPTS_<name>=...] $0 MESH OUT_DIR JOB... (see the comment at the top)" >&2
    exit 2
fi
mesh=$1
out=$2
shift 2
name=$(basename "$mesh" | cut -d. -f1)
data=${TMPDIR:-/tmp}/picawarp_${name}_400
mkdir -p "$out"
speed="python3 benchmarks/train_speed.py --device cuda --data $data --psnr 30 --eval-views 5 --steps 10"
occupancy="--pipelines occupancy --budget 15 --eval-every 0.1 --eval-after 1.2"
hash="--pipelines hash --budget 15 --eval-every 0.05 --eval-after 0.2"
seed_torch="--pipelines torch --rays 1024 --samples 64 --budget 40 --eval-every 0.25 --eval-after 12"

job() {  # NAME LIMIT_S COMMAND...: its output kept, a line in jobs.txt, the pack refreshed
    local job_name=$1 limit=$2 start=$SECONDS
    shift 2
    timeout "$limit" "$@" > "$out/$job_name.txt" 2>&1
    local rc=$?
    echo "$job_name rc=$rc $((SECONDS - start)) s: $(grep -E '^(occupancy|hash|torch) |passed|failed' "$out/$job_name.txt" | tail -1)" | tee -a "$out/jobs.txt"
    tar -czf "$out.tgz" -C "$(dirname "$out")" "$(basename "$out")"
}

if [ ! -f "$out/env.txt" ]; then
    { nvidia-smi --query-gpu=name,driver_version --format=csv
      python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"; } > "$out/env.txt" 2>&1
fi
cat "$out/env.txt"
if [ ! -f "$data/transforms_train.json" ]; then
    job dataset 300 python3 -m picawarp.make_dataset "$mesh" "$data" --res 400 --views 100 --quiet --overwrite
fi
for j in "$@"; do
    seed=${j##*_}
    case $j in
        profile) job profile 200 python3 benchmarks/occupancy_profile.py --device cuda --data "$data" \
                     --steps 400 --every 100 --trace-steps 20 --out "$out/profile.json" ;;
        profilehash) job profilehash 200 python3 benchmarks/occupancy_profile.py --device cuda \
                         --data "$data" --field hash --steps 400 --every 100 --trace-steps 20 \
                         --out "$out/profilehash.json" ;;
        hashkernels) job hashkernels 200 python3 benchmarks/hash_encoding_speed.py --device cuda \
                         --out "$out/hashkernels.json" ;;
        mlp) job mlp 200 python3 benchmarks/mlp_step.py --batches 262144 --precisions bf16 \
                 --variants fused fused-cat fused-warp --steps 40 --out "$out/mlp.json" ;;
        tests) job tests 300 python3 -m pytest -q -p no:cacheprovider tests/test_graphs.py tests/test_occupancy.py tests/test_hash_encoding.py \
                   tests/test_field.py tests/test_cubify.py -k "cuda or graphed or field" ;;
        occ_[0-9]*) job "$j" 150 $speed $occupancy --seed "$seed" --out "$out/$j.json" ;;
        hash_[0-9]*) job "$j" 150 $speed $hash --seed "$seed" --out "$out/$j.json" ;;
        torch_[0-9]*) job "$j" 200 $speed $seed_torch --seed "$seed" --out "$out/$j.json" ;;
        *_*) var=OPTS_${j%_*}
             if [ -z "${!var+set}" ]; then echo "$j: $var is not set" | tee -a "$out/jobs.txt"; continue; fi
             case $j in torch*) base=$seed_torch limit=200 ;; *) base=$occupancy limit=150 ;; esac
             job "$j" $limit $speed $base --seed "$seed" ${!var} --out "$out/$j.json" ;;
        *) echo "$j: unknown job" | tee -a "$out/jobs.txt" ;;
    esac
done
