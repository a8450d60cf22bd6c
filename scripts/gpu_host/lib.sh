# Sourced by the GPU host helpers (also on the CPU machine: no side effects).
# newest_ckpt DIR/: the run folder's checkpoint with the highest iteration (by number; names may hold '_').
newest_ckpt() {
  ls "$1"model_*.pt 2>/dev/null | sed -E "s/.*model_([0-9]+)\.pt$/\1 &/" | sort -n | tail -1 | cut -d" " -f2-
}
# stop_runs [EXCEPT]: SIGINT every run in /tmp/runs but EXCEPT (each writes a checkpoint of the iteration it is
# in before it exits, not lost as with SIGTERM), then wait up to 3 min for them to exit.
stop_runs() {
  local p
  for p in /tmp/runs/*.pid; do [ -e "$p" ] && [ "$p" != "/tmp/runs/${1:-}.pid" ] && kill -INT "$(cat "$p")" 2>/dev/null; done
  for p in /tmp/runs/*.pid; do
    [ -e "$p" ] && [ "$p" != "/tmp/runs/${1:-}.pid" ] || continue
    for _ in $(seq 180); do kill -0 "$(cat "$p")" 2>/dev/null || break; sleep 1; done
  done
}
