#!/usr/bin/env bash
# usage: bash scripts/gpu_host/eval_all.sh [EPISODES] [STOCHASTIC_PATTERN]   (run from the repository root)
# Evaluates every run side by side (one evaluate.py per run; finish.sh stops the runs, then calls this): each run's newest
# checkpoint, EPISODES (256) episodes on 256 envs, seed 0, deterministic; runs whose name matches the shell
# pattern STOCHASTIC_PATTERN also --stochastic; EVAL_ARGS (e.g. --trace) go to every evaluate.py. Results packed into
# $OUT/eval.tgz. Stop the runs first.
set -uo pipefail
source "$(dirname "$0")/env.sh"
eps=${1:-256}; pat=${2:-}
mkdir -p /tmp/evals
for d in /tmp/runs/*/; do
  n=$(basename "$d"); c=$(newest_ckpt "$d"); [ -n "$c" ] || continue
  python scripts/evaluate.py --checkpoint "$c" --episodes "$eps" --num_envs 256 --seed 0 --out "/tmp/evals/$n" ${EVAL_ARGS:-} \
    > "/tmp/evals/$n.log" 2>&1 &
  if [ -n "$pat" ] && [[ $n == $pat ]]; then
    python scripts/evaluate.py --checkpoint "$c" --episodes "$eps" --num_envs 256 --seed 0 --stochastic \
      --out "/tmp/evals/${n}_stoch" ${EVAL_ARGS:-} > "/tmp/evals/${n}_stoch.log" 2>&1 &
  fi
done
wait
for f in /tmp/evals/*.log; do echo "== $f"; tail -12 "$f"; done
[ -n "${OUT:-}" ] && tar -czf "$OUT/eval.tgz" -C /tmp evals && ls -la "$OUT/eval.tgz"
