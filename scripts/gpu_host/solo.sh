#!/usr/bin/env bash
# usage: bash scripts/gpu_host/solo.sh NAME SECONDS   (run from the repository root)
# Stops every run but NAME (SIGINT: each writes a final checkpoint), lets NAME run alone for SECONDS (its
# iteration time without company, in /tmp/runs/NAME.log), then stops it too and waits for all to exit.
set -uo pipefail
source "$(dirname "$0")/env.sh"
name=$1
for p in /tmp/runs/*.pid; do [ "$p" = "/tmp/runs/$name.pid" ] || kill -INT "$(cat "$p")" 2>/dev/null; done
sleep "${2:-60}"
kill -INT "$(cat "/tmp/runs/$name.pid")" 2>/dev/null
for p in /tmp/runs/*.pid; do for _ in $(seq 180); do kill -0 "$(cat "$p")" 2>/dev/null || break; sleep 1; done; done
