"""Standardise one raw Open X-Embodiment trajectory to the keys the pipeline consumes (TF graph functions)."""

from __future__ import annotations

from mosvla_jax.data.oxe.registry import LANGUAGE_CODEPOINTS, DatasetSpec, check_supported
from mosvla_jax.data.oxe.traj_ops import per_step, zeros
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError

ACTION_DIM = 7


def standardize_trajectory(traj: dict, spec: DatasetSpec) -> dict:
    """Apply `spec.transform` to a raw trajectory and pick the standard keys.

    Works eagerly and inside `tf.data.Dataset.map` (only TF ops on tensor values).

    Args:
      traj: one episode's steps stacked on a leading time axis T: {"observation": {key: (T, ...)},
        "action": (T, A) or a dict of (T, ...), "language_instruction": (T,) tf.string, flags ...}, plus optional
        "episode_metadata" scalars. Images stay encoded (T,) tf.string.
      spec: the dataset's DatasetSpec (see registry.SPECS).

    Returns:
      {"image": (T',) tf.string encoded primary image ("" where the dataset has no primary camera),
       "action": (T', 7) float32 (xyz delta, rpy delta, gripper 1 = open / 0 = closed),
       "instruction": (T',) tf.string lowercased UTF-8, "proprio": (T', P) float32 (P = spec.proprio_dim; 8
       zeros for NONE), "dataset_name": (T',) tf.string}; T' = T, or T - 2 for Bridge.

    Raises:
      InvalidInputError if the dataset is unsupported, or its trajectory lacks a key the spec needs, or the
      transform does not give (T, 7) actions.
    """
    check_supported(spec)
    try:
        out = spec.transform(traj)
    except KeyError as missing:
        raise InvalidInputError(
            f"dataset {spec.name!r}: its transform needs the field {missing}, which the "
            f"trajectory lacks (it has {_describe(traj)})"
        ) from None
    action = _action(out, spec)
    T = tf.shape(action)[0]
    observation = out.get("observation", {})
    return {
        "image": _observation(observation, spec.primary_image, spec)
        if spec.primary_image is not None
        else tf.fill(tf.reshape(T, [1]), ""),
        "action": action,
        "instruction": tf.strings.lower(tf.reshape(_language(out, spec), [-1]), encoding="utf-8"),
        "proprio": _proprio(observation, action, spec),
        "dataset_name": tf.fill(tf.reshape(T, [1]), spec.name),
    }


def _action(traj: dict, spec: DatasetSpec) -> tf.Tensor:
    action = traj.get("action")
    if not isinstance(action, tf.Tensor) or action.shape.rank != 2 or action.shape[-1] not in (None, ACTION_DIM):
        shape = getattr(action, "shape", type(action).__name__)
        raise InvalidInputError(
            f"dataset {spec.name!r}: its transform gave actions of shape {shape}, not "
            f"(T, {ACTION_DIM}); is the raw action layout the one the spec expects?"
        )
    return tf.ensure_shape(tf.cast(action, tf.float32), [None, ACTION_DIM])


def _observation(observation: dict, key: str, spec: DatasetSpec) -> tf.Tensor:
    if key not in observation:
        raise InvalidInputError(
            f"dataset {spec.name!r}: no observation key {key!r} (observation keys: {sorted(observation)})"
        )
    return observation[key]


def _language(traj: dict, spec: DatasetSpec) -> tf.Tensor:
    path = "language_instruction" if spec.language == LANGUAGE_CODEPOINTS else spec.language
    head, _, rest = path.partition("/")
    if head not in traj or (rest and rest not in traj[head]):
        raise InvalidInputError(
            f"dataset {spec.name!r}: no instruction at {path!r} (the trajectory has {_describe(traj)})"
        )
    return traj[head][rest] if rest else traj[head]


def _proprio(observation: dict, action: tf.Tensor, spec: DatasetSpec) -> tf.Tensor:
    parts = [
        zeros(action, 1) if key is None else per_step(_observation(observation, key, spec)) for key in spec.proprio
    ]
    proprio = tf.concat(parts, axis=-1) if parts else zeros(action, 0)
    if spec.proprio_dim is not None:
        width = proprio.shape[-1]
        if width is not None and width != spec.proprio_dim:
            raise InvalidInputError(
                f"dataset {spec.name!r}: proprio keys {spec.proprio} give {width} values per "
                f"step, expected {spec.proprio_dim}"
            )
        proprio = tf.ensure_shape(proprio, [None, spec.proprio_dim])
    return proprio


def _describe(traj: dict) -> str:
    return ", ".join(f"{k}/{{{', '.join(sorted(v))}}}" if isinstance(v, dict) else k for k, v in sorted(traj.items()))
