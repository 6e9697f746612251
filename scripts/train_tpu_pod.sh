#!/usr/bin/env bash
# Train on a TPU pod slice: this script runs on every worker VM of the slice, with the same arguments, and jax
# reads the worker's id, the worker count and the coordinator from the TPU VM metadata (num_processes = -1).
#
# Usage, from your machine, with the repository and its venv at the same path on every worker:
#   gcloud compute tpus tpu-vm ssh NAME --zone=ZONE --worker=all --command="cd mosvla_jax && \
#       MOSVLA_PYTHON=.venv/bin/python scripts/train_tpu_pod.sh --config configs/oxe_magic_soup.py \
#       --config.data.data_dir=data/oxe --config.model.pretrained=checkpoints/openvla-7b"
# CPU dry run: MOSVLA_LAUNCH_LOCAL_PROCESSES=2 MOSVLA_PYTHON=.venv/bin/python scripts/train_tpu_pod.sh ...
set -euo pipefail

export MOSVLA_NUM_PROCESSES="${MOSVLA_NUM_PROCESSES:--1}"
exec bash "$(dirname "${BASH_SOURCE[0]}")/launch_process.sh" "$@"
