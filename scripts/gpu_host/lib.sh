# Sourced by the GPU host helpers (also on the CPU machine: no side effects).
# newest_ckpt DIR/: the run folder's checkpoint with the highest iteration (by number; names may hold '_').
newest_ckpt() {
  ls "$1"model_*.pt 2>/dev/null | sed -E "s/.*model_([0-9]+)\.pt$/\1 &/" | sort -n | tail -1 | cut -d" " -f2-
}
