"""Checkpoint conversion: OpenVLA (Hugging Face safetensors) -> mosvla_jax orbax checkpoints.

python -m mosvla_jax.convert.openvla SRC DST
"""
