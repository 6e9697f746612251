#!/usr/bin/env bash
# Train on one GPU host: one process that drives all of the host's GPUs (jax sees every local GPU; the mesh
# spans them, config.mesh).
#
# Usage (from the repository root; the train.py flags pass through):
#   scripts/train_gpu_host.sh --config configs/oxe_magic_soup.py --config.data.data_dir=data/oxe \
#       --config.model.pretrained=checkpoints/openvla-7b
#   CUDA_VISIBLE_DEVICES=0,1 scripts/train_gpu_host.sh ...          # only some of the GPUs
#   MOSVLA_LAUNCH_LOCAL_PROCESSES=2 MOSVLA_PYTHON=.venv/bin/python scripts/train_gpu_host.sh ...  # CPU dry run
set -euo pipefail

exec bash "$(dirname "${BASH_SOURCE[0]}")/launch_process.sh" "$@"
