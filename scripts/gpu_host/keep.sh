#!/usr/bin/env bash
# On the local machine, after a poll.sh call: unpack the runs it brought back and keep each run's newest
# checkpoint (with config.json) in .gpuckpt/NAME/ for the next run's --checkpoint.
# usage: bash scripts/gpu_host/keep.sh FILES_AT/pack.tgz [DEST]   (run from the repository root; DEST
# defaults to ../gpu/runs, outside the checkout; an existing DEST/<run> is extended, never overwritten)
set -euo pipefail
source "$(dirname "$0")/lib.sh"
pack=$1; dest=${2:-../gpu/runs}
mkdir -p "$dest"
tar -xzkf "$pack" -C "$dest" 2>/dev/null || true   # -k: keep files already there
for d in "$dest"/tmp/runs/*/; do
  [ -d "$d" ] || continue
  name=$(basename "$d")
  newest=$(newest_ckpt "$d")
  [ -n "$newest" ] || continue
  mkdir -p ".gpuckpt/$name"
  cp -n "$newest" "$d"config.json ".gpuckpt/$name/" 2>/dev/null || true
  echo "$name: $(basename "$newest") kept in .gpuckpt/$name (next: --checkpoint .gpuckpt/$name)"
done
