#!/usr/bin/env bash
# five_minutes.sh SEEDS [LEVERS] [ENVS]: the step graph checked (stepcheck.py), the PPO iteration timed
# (benchmark.py --compare LEVERS, default eager_step,default), then one 5-minute run per seed of the comma list SEEDS
# from scratch, one after another, alone on the card, each evaluated (256 episodes, seed 0, mean action).
# Reports in /tmp/ev (chain_times.txt says where it is), runs in /tmp/runs/five_s<SEED>; start it detached and bring
# the runs back with bring.sh (OUT) while it runs: a run is lost with the host.
set -uo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
SEEDS=${1:?usage: five_minutes.sh SEEDS [LEVERS] [ENVS]}; LEVERS=${2:-eager_step,default}; ENVS=${3:-1024}
mkdir -p /tmp/ev
stamp() { echo "$1 $(date +%T)" >> /tmp/ev/chain_times.txt; }
nvidia-smi --query-gpu=name,memory.total --format=csv > /tmp/ev/gpu.txt 2>&1
stamp "stepcheck start"
python scripts/gpu_host/stepcheck.py --num_envs "$ENVS" > /tmp/ev/stepcheck.txt 2>&1; stamp "stepcheck rc=$?"
python scripts/benchmark.py --task thin_obstacle --num_envs "$ENVS" --iterations 3 --compare "$LEVERS" \
  --json /tmp/ev/levers.json > /tmp/ev/levers.txt 2>&1; stamp "bench rc=$?"
for S in ${SEEDS//,/ }; do
  stamp "run s$S start"
  python scripts/train.py --task thin_obstacle --num_envs "$ENVS" --seed "$S" --max_minutes 5 --keep_checkpoints 3 \
    --log_dir "/tmp/runs/five_s$S" --set train.save_interval=10 > "/tmp/runs/five_s$S.log" 2>&1
  ck=$(newest_ckpt "/tmp/runs/five_s$S/")
  stamp "eval s$S $ck"
  [ -n "$ck" ] && python scripts/evaluate.py --checkpoint "$ck" --num_envs 256 --episodes 256 --seed 0 --trace \
    --out "/tmp/ev/five_s$S" > "/tmp/ev/eval_s$S.txt" 2>&1
done
stamp "done"
