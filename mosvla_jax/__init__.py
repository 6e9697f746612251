"""MoS-VLA in JAX."""
