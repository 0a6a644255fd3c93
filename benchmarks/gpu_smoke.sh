#!/usr/bin/env bash
# Every user-facing path of picawarp on the GPU, end to end, each output checked
# (benchmarks/gpu_smoke.py says which commands and checks; under 5 minutes on one H100):
#
#   benchmarks/gpu_smoke.sh [WORK_DIR] [gpu_smoke.py options...]
#
# WORK_DIR (default /tmp/picawarp_smoke) holds the runs and each step's log; the table is
# printed and written to WORK_DIR/gpu_smoke.json. Exit code 1 if any check failed.
set -euo pipefail
cd "$(dirname "$0")/.."
# a checkout run without `pip install -e .` (a GPU machine with no package index): picawarp.kernels
# is the top-level kernels/ folder, which only the install maps; a link stands in for it
python3 -c "import picawarp.kernels.rays" 2>/dev/null || { rmdir picawarp/kernels 2>/dev/null; ln -sfn ../kernels picawarp/kernels; }
work=${1:-/tmp/picawarp_smoke}
shift || true
exec python3 benchmarks/gpu_smoke.py --work "$work" --out "$work/gpu_smoke.json" "$@"
