#!/usr/bin/env bash
# The CUDA path end to end, then the paper preset's per-step figures on this machine's GPU(s).
#
#   benchmarks/gpu_check.sh [WORKDIR]          (default WORKDIR: /tmp/wscloc-gpu-check)
#
# 1. `wscloc run --preset quick --device cuda` on the built-in room: every stage on the GPU
#    (SIFT and SfM run on the CPU, as they must); its table, log and eval metrics in WORKDIR.
# 2. benchmarks/gpu_steps.py on that run: the paper preset's NeRF and pose steps/s, rays/s,
#    images/s, peak GPU memory and the projected wall time of a full paper-preset run.
# 3. With several GPUs: `wscloc nerf --preset paper --nproc N` (DDP over all of them) against
#    one GPU, at the paper's batch and at N times it; training rays/s from RUN/nerf/metrics.json.
# Everything it measures is in WORKDIR/gpu_check.txt (and the JSON files beside it).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
WORK=${1:-/tmp/wscloc-gpu-check}
mkdir -p "$WORK"
REPORT="$WORK/gpu_check.txt"
python -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'gpu_check: no CUDA device')"
GPUS=$(python -c "import torch; print(torch.cuda.device_count())")
{ date -u; nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; } | tee "$REPORT"

start=$(date +%s)
python -m wscloc run builtin "$WORK/quick-run" --preset quick --device cuda --quiet \
    > "$WORK/quick-table.txt" 2> "$WORK/quick-log.txt"
{ echo "quick preset, whole run on CUDA: $(( $(date +%s) - start )) s"; cat "$WORK/quick-table.txt"; } | tee -a "$REPORT"

python benchmarks/gpu_steps.py "$WORK/quick-run" --device cuda --out "$WORK/gpu_steps.json" | tee -a "$REPORT"

if [ "$GPUS" -gt 1 ]; then
    for case in "1 1536" "$GPUS 1536" "$GPUS $(( 1536 * GPUS ))"; do
        set -- $case
        dir="$WORK/ddp-$1x$2"
        rm -rf "$dir" && mkdir -p "$dir" && cp -r "$WORK/quick-run/." "$dir/" && rm -rf "$dir/nerf" "$dir/labels/refined"
        python -m wscloc nerf "$dir" --preset paper --steps 300 --quiet --max-test-views 1 --nproc "$1" \
            --set rays_per_step="$2" --set checkpoint_every=100000 --set eval_max_frames=1 2> "$dir.log"
        python - "$dir" "$1" "$2" <<'PY' | tee -a "$REPORT"
import json, sys
m = json.load(open(f"{sys.argv[1]}/nerf/metrics.json"))
gpus, rays = int(sys.argv[2]), int(sys.argv[3])
print(f"nerf (paper) on {gpus} GPU(s), {rays} rays/step: {m['steps'] / m['train_seconds']:.2f} steps/s, "
      f"{m['steps'] * rays / m['train_seconds']:.0f} rays/s (training loop, {m['steps']} steps)")
PY
    done
fi
echo "figures: $REPORT"
