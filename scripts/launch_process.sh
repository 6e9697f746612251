#!/usr/bin/env bash
# One training process: sets the environment its jax.distributed start-up reads, then runs train.py.
#
# Usage (from the repository root; the train.py flags pass through):
#   scripts/launch_process.sh --config configs/oxe_magic_soup.py --config.data.data_dir=data/oxe
#
# The host-kind launchers (train_gpu_host.sh, train_slurm.sbatch, train_tpu_pod.sh) call this script. What a
# process joins comes from the caller's environment (mosvla_jax/training/distributed.py):
#   MOSVLA_NUM_PROCESSES         unset, 0 or 1: one process; -1: jax detects the SLURM job or TPU pod itself
#   MOSVLA_COORDINATOR_ADDRESS   host:port of process 0, and MOSVLA_PROCESS_ID, for a count given by hand
#   MOSVLA_PYTHON                the interpreter (default: python)
#
# Dry run on a CPU: MOSVLA_LAUNCH_LOCAL_PROCESSES=N starts N processes of this script on 127.0.0.1 (a free port,
# JAX_PLATFORMS=cpu, gloo collectives), waits for all of them and fails with the first failure, stopping the rest.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
python="${MOSVLA_PYTHON:-python}"
local_processes="${MOSVLA_LAUNCH_LOCAL_PROCESSES:-}"

if [[ -z "$local_processes" ]]; then
  exec "$python" "$root/train.py" "$@"
fi

if ! [[ "$local_processes" =~ ^[1-9][0-9]*$ ]]; then
  echo "error: MOSVLA_LAUNCH_LOCAL_PROCESSES=$local_processes is not a positive number of processes" >&2
  exit 2
fi
port="$("$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
echo "launch: $local_processes local processes, coordinator 127.0.0.1:$port" >&2

pids=()
stop_all() { kill "${pids[@]}" 2>/dev/null || true; }
trap 'stop_all; exit 130' INT TERM
for ((id = 0; id < local_processes; id++)); do
  MOSVLA_LAUNCH_LOCAL_PROCESSES="" MOSVLA_NUM_PROCESSES="$local_processes" MOSVLA_PROCESS_ID="$id" \
    MOSVLA_COORDINATOR_ADDRESS="127.0.0.1:$port" JAX_PLATFORMS=cpu bash "${BASH_SOURCE[0]}" "$@" &
  pids+=("$!")
done

status=0
for _ in "${pids[@]}"; do
  code=0
  wait -n || code=$?
  if ((code != 0 && status == 0)); then
    status=$code
    echo "launch: a process exited with status $code; stopping the others" >&2
    stop_all
  fi
done
exit "$status"
