"""Trained models as robot policies: MoSVLAPolicy (load, adapt from one demonstration, act), the Skill it
adapts to, and OpenVLA's converted checkpoints (policy.openvla.PretrainedPolicy)."""

from mosvla_jax.policy.policy import MoSVLAPolicy, PoorFitWarning
from mosvla_jax.policy.skill import Skill

__all__ = ["MoSVLAPolicy", "PoorFitWarning", "Skill"]
