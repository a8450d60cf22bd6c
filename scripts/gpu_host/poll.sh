#!/usr/bin/env bash
# usage: bash scripts/gpu_host/poll.sh SECONDS   (run from the repository root)
set -uo pipefail
source "$(dirname "$0")/env.sh"
alive() { for p in /tmp/runs/*.pid; do [ -e "$p" ] && kill -0 "$(cat "$p")" 2>/dev/null && return 0; done; return 1; }
end=$(( $(date +%s) + ${1:-60} ))
while [ "$(date +%s)" -lt "$end" ] && alive; do sleep 5; done
for log in /tmp/runs/*.log; do
  [ -e "$log" ] || continue
  name=$(basename "$log" .log)
  state=dead; kill -0 "$(cat /tmp/runs/$name.pid 2>/dev/null)" 2>/dev/null && state=alive
  echo "=== $name ($state)"
  sed 's/\x1b\[[0-9;]*m//g' "$log" | grep -E "Learning iteration|Mean reward|Mean episode length|distance:|fall:|Iteration time|Total time|Error|error" | tail -9
  sed 's/\x1b\[[0-9;]*m//g' "$log" | grep -iE "traceback|error|warning" | sort | uniq -c | tail -4
done
nvidia-smi --query-gpu=name,memory.used,utilization.gpu --format=csv,noheader 2>/dev/null
[ -n "${OUT:-}" ] || exit 0
files=()
for d in /tmp/runs/*/; do
  [ -d "$d" ] || continue
  newest=$(newest_ckpt "$d")
  [ -n "$newest" ] && files+=("$newest")
  for f in "$d"model_*.pt; do
    [ -e "$f" ] || continue
    n=$(basename "$f" .pt); n=${n#model_}
    [ $(( n % 50 )) -eq 0 ] && [ "$f" != "$newest" ] && files+=("$f")
  done
  files+=($(ls "$d"events.* "$d"*.json 2>/dev/null))
done
files+=(/tmp/runs/*.log)
[ ${#files[@]} -gt 0 ] && tar -czf "$OUT/pack.tgz" "${files[@]}" 2>/dev/null && ls -la "$OUT/pack.tgz"
