#!/usr/bin/env bash
# Train as a SLURM job: one process per node, each driving all of its node's GPUs; jax reads the process count,
# the process ids and the coordinator (the job's first node) from SLURM's variables (num_processes = -1).
#
# Usage (submit from the repository root; edit the #SBATCH lines to your cluster; the train.py flags pass through):
#   sbatch scripts/train_slurm.sbatch --config configs/oxe_magic_soup.py --config.data.data_dir=data/oxe \
#       --config.model.pretrained=checkpoints/openvla-7b
#   MOSVLA_PYTHON=.venv/bin/python sbatch scripts/train_slurm.sbatch ...   # sbatch passes the environment on
# CPU dry run without SLURM: MOSVLA_LAUNCH_LOCAL_PROCESSES=2 MOSVLA_PYTHON=.venv/bin/python \
#   bash scripts/train_slurm.sbatch ...
#SBATCH --job-name=mosvla
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --time=48:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail

# sbatch runs a copy of this file from its spool folder: find the launcher from where the job was submitted
root="${SLURM_SUBMIT_DIR:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)}"
launcher="$root/scripts/launch_process.sh"

if [[ -n "${MOSVLA_LAUNCH_LOCAL_PROCESSES:-}" ]]; then
  exec bash "$launcher" "$@"  # the dry run: the launcher starts the local processes itself
fi

export MOSVLA_NUM_PROCESSES="${MOSVLA_NUM_PROCESSES:--1}"
# jax's SLURM detection would give each process one GPU (the one numbered SLURM_LOCALID); with one process per
# node, each process takes all of its node's GPUs instead
gpus="${SLURM_GPUS_ON_NODE:-$(nvidia-smi --list-gpus | wc -l)}"
export JAX_LOCAL_DEVICE_IDS="${JAX_LOCAL_DEVICE_IDS:-$(seq -s, 0 $((gpus - 1)))}"
srun --ntasks-per-node=1 bash "$launcher" "$@"
