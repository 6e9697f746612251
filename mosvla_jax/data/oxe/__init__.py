"""Open X-Embodiment datasets as OpenVLA reads them: per-dataset TF transforms, registry, mixtures.

from mosvla_jax.data.oxe import spec_for, standardize_trajectory
ds = ds.map(lambda traj: standardize_trajectory(traj, spec_for("bridge_orig")))
"""

from mosvla_jax.data.oxe.mixtures import EVALUATION_ONLY, MIXTURES, epoch_length, mixture_probabilities
from mosvla_jax.data.oxe.registry import SPECS, DatasetSpec, ProprioEncoding, spec_for
from mosvla_jax.data.oxe.standardize import standardize_trajectory

__all__ = [
    "EVALUATION_ONLY",
    "MIXTURES",
    "SPECS",
    "DatasetSpec",
    "ProprioEncoding",
    "epoch_length",
    "mixture_probabilities",
    "spec_for",
    "standardize_trajectory",
]
