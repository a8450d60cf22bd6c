# Sourced by the GPU host helpers: the staged wheels (/tmp/site) and this checkout on the path.
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
export PYTHONPATH=/tmp/site:$PWD
export PYTHONUNBUFFERED=1
mkdir -p /tmp/runs
# Kernels compiled ahead of time (scripts/gpu_host/aot.py), carried as .gpucache/wcache.tgz: unpacked once.
if [ -f .gpucache/wcache.tgz ]; then
  [ -d /tmp/wc ] || { mkdir -p /tmp/wc && tar -xzf .gpucache/wcache.tgz -C /tmp/wc; }
  export WARP_CACHE_PATH=/tmp/wc
fi
