#!/usr/bin/env bash
# One command that uses a short stretch of GPU time whole: check the scan kernels on CUDA, time the default
# against the scan levers (model_stats.py, mamba, 4096 envs), then start the training with the fastest variant that
# passed the checks (the default unless a lever is >= 3% faster on the mini-batch), and poll it until SECONDS after
# the start.
# usage: bash scripts/gpu_host/window.sh NAME SECONDS [train.py args ...]   (repository root, after the staged wheels are unpacked)
#        NAME "-": check and time only, start nothing
# output: $OUT/window.txt (checks, timings, choice) and, from poll.sh, $OUT/pack.tgz
set -uo pipefail
source "$(dirname "$0")/env.sh"
name=$1; secs=$2; shift 2
t_start=$(date +%s)
out=${OUT:-/tmp}/window.txt
log() { echo "$*" | tee -a "$out"; }
log "$(nvidia-smi --query-gpu=name,memory.used,utilization.gpu --format=csv,noheader)"
python scripts/gpu_host/scancheck.py fused fused_shuffle fused_shuffle_s4_r128 > /tmp/scancheck.txt 2>&1
grep -E "FAIL|scancheck:" /tmp/scancheck.txt | tee -a "$out"
passed() { ! grep -E "impl=$1 " /tmp/scancheck.txt | grep -q FAIL && grep -qE "impl=$1 .*PASS" /tmp/scancheck.txt; }

# variant: scancheck impl | model_stats flags | train.py --set overrides
variants=(
  "fused||"
  "fused_shuffle|--scan_reduce shuffle --scan_fast_math|train.model.scan.experimental.reduce=shuffle train.model.scan.experimental.fast_math=True"
  "fused_shuffle_s4_r128|--scan_reduce shuffle --scan_fast_math --scan_state_split 4 --scan_max_registers 128|train.model.scan.experimental.reduce=shuffle train.model.scan.experimental.fast_math=True train.model.scan.experimental.state_split=4 train.model.scan.experimental.max_registers=128"
)
best_ms=""; best_set=""; default_ms=""
for v in "${variants[@]}"; do
  IFS="|" read -r impl flags sets <<< "$v"
  passed "$impl" || { log "=== $impl: scancheck failed, not timed"; continue; }
  python scripts/model_stats.py --policy mamba --repeats 2 $flags > /tmp/ms.txt 2>&1
  ms=$(awk '$1 == "train_minibatch_ms" {gsub(",", "", $2); print $2}' /tmp/ms.txt)
  log "=== $impl ($flags): $(grep -E "^(rollout_ms|train_minibatch_ms|train_minibatch_peak|scan_fwd_bwd)" /tmp/ms.txt | tr -s ' ' | tr '\n' ';')"
  [ -n "$ms" ] || continue
  [ -n "$default_ms" ] || default_ms=$ms
  if [ -z "$best_ms" ] || awk -v a="$ms" -v b="$default_ms" -v c="$best_ms" 'BEGIN {exit !(a < 0.97 * b && a < c)}'; then
    best_ms=$ms; best_set=$sets
  fi
done
log "choice: ${best_set:-defaults} (${best_ms:-?} ms per mini-batch; default ${default_ms:-?} ms)"
[ "$name" = "-" ] && exit 0
bash "$(dirname "$0")/start.sh" "$name" "$@" ${best_set:+--set $best_set} | tee -a "$out"
left=$(( secs - ($(date +%s) - t_start) ))
[ "$left" -gt 5 ] && bash "$(dirname "$0")/poll.sh" "$left"
