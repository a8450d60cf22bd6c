# Sourced by the GPU host helpers: the staged wheels (/tmp/site) and this checkout on the path.
export PYTHONPATH=/tmp/site:$PWD
export PYTHONUNBUFFERED=1
mkdir -p /tmp/runs
