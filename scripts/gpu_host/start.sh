#!/usr/bin/env bash
# usage: bash scripts/gpu_host/start.sh NAME [train.py args ...]   (run from the repository root)
set -euo pipefail
source "$(dirname "$0")/env.sh"
name=$1; shift
[ -e "/tmp/runs/$name" ] && { echo "run /tmp/runs/$name exists: pick another NAME" >&2; exit 1; }
setsid nohup python scripts/train.py --log_dir "/tmp/runs/$name" "$@" > "/tmp/runs/$name.log" 2>&1 < /dev/null &
echo $! > "/tmp/runs/$name.pid"
echo "started $name (pid $(cat /tmp/runs/$name.pid)): $*"
