"""Small graph-safe helpers the per-dataset transforms share (trajectory = dict of (T, ...) tensors)."""

from __future__ import annotations

from mosvla_jax.data.tf_setup import tf

METADATA_KEY = "episode_metadata"  # per-episode scalars: never sliced along time


def copy_traj(traj: dict) -> dict:
    """A shallow copy of `traj` whose "observation" dict is copied too, so transforms never mutate their input."""
    out = dict(traj)
    if "observation" in out:
        out["observation"] = dict(out["observation"])
    return out


def slice_steps(traj: dict, start: int | None = None, stop: int | None = None) -> dict:
    """Keep steps [start:stop] of every (T, ...) tensor of `traj` (nested dicts included, episode metadata not)."""

    def cut(tree):
        if isinstance(tree, dict):
            return {k: cut(v) for k, v in tree.items()}
        return tree[start:stop]

    return {k: (v if k == METADATA_KEY else cut(v)) for k, v in traj.items()}


def f32(x: tf.Tensor) -> tf.Tensor:
    """Cast to float32 (booleans become 0/1)."""
    return tf.cast(x, tf.float32)


def column(x: tf.Tensor, index: int = 0) -> tf.Tensor:
    """Element `index` of a per-step vector (T, k) as a (T, 1) float32 column; a per-step scalar (T,) becomes
    (T, 1) whatever `index` is (a scalar is its own first and last element)."""
    x = f32(x)
    if x.shape.rank == 1:
        return x[:, None]
    return x[:, index : index + 1] if index != -1 else x[:, -1:]


def zeros(like: tf.Tensor, width: int) -> tf.Tensor:
    """(T, width) float32 zeros with the T of `like` (T, ...)."""
    return tf.zeros(tf.stack([tf.shape(like)[0], width]), tf.float32)


def cat(*parts: tf.Tensor) -> tf.Tensor:
    """Concatenate (T, k_i) parts into (T, sum k_i) float32."""
    return tf.concat([f32(p) for p in parts], axis=-1)


def per_step(x: tf.Tensor) -> tf.Tensor:
    """Make a per-step feature (T,) or (T, k) a (T, k) float32 matrix (a scalar per step becomes (T, 1))."""
    x = f32(x)
    return x[:, None] if x.shape.rank == 1 else x
