#!/usr/bin/env bash
# usage: bash scripts/gpu_host/stop.sh NAME [NAME ...]   (run from the repository root)
# Stops the named runs only (SIGINT by pid: each finishes its iteration and writes a final checkpoint) and waits
# for them; the other runs go on. Safe in the same call as commands that name the run.
set -uo pipefail
source "$(dirname "$0")/lib.sh"
[ $# -gt 0 ] || { echo "stop.sh: name at least one run" >&2; exit 2; }
stop_run "$@"
