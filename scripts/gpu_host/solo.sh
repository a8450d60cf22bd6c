#!/usr/bin/env bash
# usage: bash scripts/gpu_host/solo.sh NAME SECONDS   (run from the repository root)
# Stops every run but NAME (SIGINT, final checkpoints), lets NAME run alone for SECONDS (its iteration time
# without company, in /tmp/runs/NAME.log), then stops it too.
set -uo pipefail
source "$(dirname "$0")/env.sh"
stop_runs "$1"
sleep "${2:-60}"
stop_runs
