#!/usr/bin/env bash
# usage: bash scripts/gpu_host/bring.sh SECONDS   (run from the repository root)
# Like poll.sh (waits up to SECONDS, prints each run's last iteration summary), but brings every run back as
# separate files that fit the transfer limits: $OUT/NAME.pt (its newest checkpoint) and $OUT/NAME.tgz (its
# config.json, event files and log). On the local machine, scripts/bank.py files them into pretrained/.
set -uo pipefail
source "$(dirname "$0")/env.sh"
OUT_SAVED=${OUT:-}
OUT= bash "$(dirname "$0")/poll.sh" "${1:-60}"
[ -n "$OUT_SAVED" ] || exit 0
for d in /tmp/runs/*/; do
  [ -d "$d" ] || continue
  name=$(basename "$d")
  newest=$(newest_ckpt "$d")
  [ -n "$newest" ] && cp "$newest" "$OUT_SAVED/$name.pt" && echo "brought $newest"
  tar -czf "$OUT_SAVED/$name.tgz" -C /tmp/runs "$name/config.json" $(cd /tmp/runs && ls "$name"/events.* 2>/dev/null) \
    "$name.log" 2>/dev/null
done
ls -la "$OUT_SAVED"
