# Sourced by the GPU host helpers (also on the local machine: no side effects).
# newest_ckpt DIR/: the run folder's checkpoint with the highest iteration (by number; names may hold '_').
newest_ckpt() {
  ls "$1"model_*.pt 2>/dev/null | sed -E "s/.*model_([0-9]+)\.pt$/\1 &/" | sort -n | tail -1 | cut -d" " -f2-
}
# pid_alive PID: the process runs (an exited one its parent has not reaped yet, a zombie, counts as gone).
pid_alive() {
  kill -0 "$1" 2>/dev/null && [ "$(sed 's/.*) //' "/proc/$1/stat" 2>/dev/null | cut -d' ' -f1)" != Z ]
}
# stop_run NAME ...: SIGINT the named runs only (by their pid files in ${RUNS_DIR:-/tmp/runs}), then wait up to
# 3 min for each to write its final checkpoint and exit. By pid, not `pkill -f NAME`: that pattern also matches
# the calling shell, whose command line names the run, and kills the call with it.
stop_run() {
  local n p dir=${RUNS_DIR:-/tmp/runs}
  for n in "$@"; do
    p="$dir/$n.pid"
    [ -e "$p" ] || { echo "stop_run: no run $n (no $p)" >&2; return 1; }
    kill -INT "$(cat "$p")" 2>/dev/null
  done
  for n in "$@"; do
    for _ in $(seq 180); do pid_alive "$(cat "$dir/$n.pid")" || break; sleep 1; done
  done
}
# stop_runs [EXCEPT]: stop_run every run in ${RUNS_DIR:-/tmp/runs} but EXCEPT (SIGINT: each writes a checkpoint
# of the iteration it is in before it exits, not lost as with SIGTERM).
stop_runs() {
  local p names=()
  for p in "${RUNS_DIR:-/tmp/runs}"/*.pid; do
    [ -e "$p" ] && [ "$(basename "$p" .pid)" != "${1:-}" ] && names+=("$(basename "$p" .pid)")
  done
  stop_run "${names[@]}"
}
