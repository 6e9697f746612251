"""MoS-VLA in JAX: `from mosvla_jax import MoSVLAPolicy` (see mosvla_jax/policy/policy.py)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mosvla_jax.policy import MoSVLAPolicy, PoorFitWarning, Skill

__all__ = ["MoSVLAPolicy", "PoorFitWarning", "Skill"]


def __getattr__(name: str) -> Any:
    # imported on first use, so that `import mosvla_jax.errors` (the CLIs, the data generator) stays light
    if name in __all__:
        from mosvla_jax import policy

        return getattr(policy, name)
    raise AttributeError(f"module 'mosvla_jax' has no attribute {name!r}")
