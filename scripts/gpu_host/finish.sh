#!/usr/bin/env bash
# usage: bash scripts/gpu_host/finish.sh [EPISODES]   (run from the repository root)
set -uo pipefail
source "$(dirname "$0")/env.sh"
# SIGINT, not SIGTERM: train.py then writes a checkpoint of the iteration it is in before it exits
for p in /tmp/runs/*.pid; do [ -e "$p" ] && kill -INT "$(cat "$p")" 2>/dev/null; done
for p in /tmp/runs/*.pid; do
  [ -e "$p" ] || continue
  for _ in $(seq 180); do kill -0 "$(cat "$p")" 2>/dev/null || break; sleep 1; done
done
for d in /tmp/runs/*/; do
  [ -d "$d" ] || continue
  newest=$(newest_ckpt "$d")
  [ -n "$newest" ] || continue
  out=/tmp/evals/$(basename "$d")
  mkdir -p "$out"
  python scripts/evaluate.py --checkpoint "$newest" --episodes "${1:-256}" --num_envs 256 --seed 0 --out "$out" \
    2>&1 | tail -15
done
[ -n "${OUT:-}" ] && [ -d /tmp/evals ] && tar -czf "$OUT/eval.tgz" /tmp/evals && ls -la "$OUT/eval.tgz"
