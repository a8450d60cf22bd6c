#!/usr/bin/env bash
# usage: bash scripts/gpu_host/envcount.sh SOLO_SECONDS N1 N2 ... [-- train.py args]   (run from the repository root)
# The env-count comparison: one default mamba run per env count (run mamba_e<N>, same seed and settings), all
# on this GPU at once. The first runs alone for SOLO_SECONDS (its iteration time without company), then the
# others start. Learning per iteration does not depend on the company; wall-clock does, so stop.sh gives the
# largest one a solo stretch at the end. On a GPU of ~80 GB the 4096-env run (~61 GB cached) gets
# train.torch_memory_fraction=0.6 when it shares the card.
set -euo pipefail
source "$(dirname "$0")/env.sh"
solo=$1; shift
counts=(); while [ $# -gt 0 ] && [ "$1" != "--" ]; do counts+=("$1"); shift; done
[ $# -gt 0 ] && shift
[ ${#counts[@]} -gt 0 ] || { echo "envcount.sh: give at least one env count" >&2; exit 2; }
mem=$(nvidia-smi --query-gpu=memory.total --format=csv,noheader,nounits | head -1)
first=1
for n in "${counts[@]}"; do
  cap=()
  if [ "$n" -ge 4096 ] && [ "${#counts[@]}" -gt 1 ] && [ "$mem" -lt 100000 ]; then
    cap=(--set train.torch_memory_fraction=0.6)
  fi
  bash "$(dirname "$0")/start.sh" "mamba_e$n" --task thin_obstacle --num_envs "$n" --seed 3 "$@" "${cap[@]}"
  [ $first = 1 ] && sleep "$solo"
  first=0
done
