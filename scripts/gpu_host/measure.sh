#!/usr/bin/env bash
# Scan correctness on CUDA, then the scan levers timed alternating (model_stats.py, mamba, 4096 envs):
# reduction, fast math, state split and register cap (scripts/gpu_host/kernel_regs.py shows their registers).
# usage: bash scripts/gpu_host/measure.sh [REPEATS]   (run from the repository root; output in $OUT/measure.txt)
set -uo pipefail
source "$(dirname "$0")/env.sh"
out=${OUT:-/tmp}/measure.txt
{
  nvidia-smi --query-gpu=name,memory.used,utilization.gpu --format=csv,noheader
  python scripts/gpu_host/scancheck.py 2>&1 | grep scancheck
  regs="--scan_state_split 4 --scan_max_registers 128"  # 4 states a pass under 128 registers: 2 blocks per SM
  for f in "" "--scan_reduce shuffle --scan_fast_math" "$regs" "--scan_reduce shuffle --scan_fast_math $regs" \
           "--scan_reduce shuffle" "--scan_reduce shuffle --scan_block 32" ""; do
    echo "=== model_stats mamba $f ($(nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader))"
    python scripts/model_stats.py --policy mamba --repeats "${1:-3}" $f 2>&1 | grep -vE "^Module|^Warp|^ +(CUDA|Devices|\"|Kernel)|cache" | tail -25
  done
} > "$out" 2>&1
cat "$out"
