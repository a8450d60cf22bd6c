#!/usr/bin/env bash
# The PPO iteration's speed at the GPU default, in one command (docs/benchmarking.md): the act graph's check, where
# a training iteration's time goes (every part synchronised, torch's profiler table), the levers side by side, and
# optionally several runs on the card at once. Each step has its own time limit, so the command ends in time.
# usage: bash scripts/gpu_host/speed.sh [TASK] [ENVS] [LEVERS] [CONCURRENT]   (run from the repository root)
#   defaults: thin_obstacle 1024 default,tile_ep3,synced_update,dt10 ""
# MPS=1 also times the concurrent runs under CUDA MPS (where the host has nvidia-cuda-mps-control).
# Output: $OUT/speed/{graphcheck,parts,levers,concurrent,concurrent_mps}.txt and the JSONs beside them.
set -uo pipefail
source "$(dirname "$0")/env.sh"
task=${1:-thin_obstacle}; envs=${2:-1024}
levers=${3:-default,tile_ep3,synced_update,dt10}
conc=${4:-}
out=${OUT:-/tmp}/speed; mkdir -p "$out"
nvidia-smi --query-gpu=name,memory.used,utilization.gpu --format=csv,noheader | tee "$out/gpu.txt"
timeout 150 python scripts/gpu_host/graphcheck.py --num_envs "$envs" > "$out/graphcheck.txt" 2>&1
grep -E "PASS|FAIL|ms" "$out/graphcheck.txt" | tail -12
timeout 200 python scripts/benchmark.py --task "$task" --num_envs "$envs" --time_parts --iterations 2 --profile \
  --json "$out/parts.json" > "$out/parts.txt" 2>&1
grep -v "^{" "$out/parts.txt" | tail -34
timeout 240 python scripts/benchmark.py --task "$task" --num_envs "$envs" --iterations 3 --compare "$levers" \
  --json "$out/levers.json" > "$out/levers.txt" 2>&1
grep -E "^\||failed|skipping" "$out/levers.txt"
if [ -n "$conc" ]; then
  timeout 300 python scripts/benchmark.py --task "$task" --num_envs "$envs" --iterations 4 --concurrent "$conc" \
    --json "$out/concurrent.json" > "$out/concurrent.txt" 2>&1
  grep -v "^{" "$out/concurrent.txt" | tail -6
  # The same under CUDA MPS (one GPU context for all processes: their kernels may run at once instead of taking
  # turns), where the host has the daemon.
  if [ "${MPS:-0}" = 1 ] && command -v nvidia-cuda-mps-control > /dev/null; then
    export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps_pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps_log
    mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
    nvidia-cuda-mps-control -d && echo "MPS daemon started"
    timeout 300 python scripts/benchmark.py --task "$task" --num_envs "$envs" --iterations 4 --concurrent "$conc" \
      --json "$out/concurrent_mps.json" > "$out/concurrent_mps.txt" 2>&1
    grep -v "^{" "$out/concurrent_mps.txt" | tail -6
    echo quit | nvidia-cuda-mps-control
  elif [ "${MPS:-0}" = 1 ]; then
    echo "MPS=1: no nvidia-cuda-mps-control on this host"
  fi
fi
