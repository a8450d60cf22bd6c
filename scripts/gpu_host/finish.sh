#!/usr/bin/env bash
# usage: bash scripts/gpu_host/finish.sh [EPISODES] [STOCHASTIC_PATTERN]   (run from the repository root)
# Stops the runs (SIGINT: each writes a final checkpoint; waits up to 3 min), then eval_all.sh: every run's
# newest checkpoint evaluated side by side, packed into $OUT/eval.tgz.
set -uo pipefail
source "$(dirname "$0")/env.sh"
stop_runs
bash "$(dirname "$0")/eval_all.sh" "$@"
