"""Write tiny real RLDS/TFDS datasets with a given raw feature layout, and read their episodes back as stacked
trajectories (dicts of (T, ...) tensors, images left encoded), the form `standardize_trajectory` takes."""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mosvla_jax.data.tf_setup import tf, tfds

IMAGE_SIDE = 4


@dataclass(frozen=True)
class Img:
    """An image feature: at step t every pixel of the 4x4 RGB PNG has value `code + t`."""

    code: int


def _feature(value, T: int):
    f = tfds.features
    if isinstance(value, dict):
        return f.FeaturesDict({k: _feature(v, T) for k, v in value.items()})
    if isinstance(value, Img):
        return f.Image(shape=(IMAGE_SIDE, IMAGE_SIDE, 3), dtype=np.uint8, encoding_format="png")
    if isinstance(value, list):  # one text per step
        return f.Text()
    value = np.asarray(value)
    assert value.shape[0] == T, f"per-step value of shape {value.shape} for T={T}"
    if value.dtype == object:
        return f.Tensor(shape=(), dtype=np.object_)
    return f.Tensor(shape=value.shape[1:], dtype=value.dtype)


def _step_value(value, t: int):
    if isinstance(value, dict):
        return {k: _step_value(v, t) for k, v in value.items()}
    if isinstance(value, Img):
        return np.full((IMAGE_SIDE, IMAGE_SIDE, 3), value.code + t, np.uint8)
    return value[t]


def _skip_image_decoding(value):
    if isinstance(value, dict):
        tree = {k: _skip_image_decoding(v) for k, v in value.items()}
        return {k: v for k, v in tree.items() if v is not None} or None
    return tfds.decode.SkipDecoding() if isinstance(value, Img) else None


def rlds_steps(steps: dict, T: int) -> dict:
    """`steps` (a tree of per-step values, leading axis T) with the RLDS flags, reward and discount added."""
    flags = {
        "is_first": np.arange(T) == 0,
        "is_last": np.arange(T) == T - 1,
        "is_terminal": np.arange(T) == T - 1,
        "reward": (np.arange(T) == T - 1).astype(np.float32),
        "discount": np.ones(T, np.float32),
    }
    return {**flags, **steps}


def write_rlds(
    root: Path,
    name: str,
    steps: dict,
    T: int,
    metadata: dict | None = None,
    version: str = "0.1.0",
    episodes: int = 1,
) -> Path:
    """Write an RLDS dataset `root/name/version` (split "train") of `episodes` copies of one episode whose steps
    have the layout of `steps` (numpy (T, ...) arrays, lists of T strings, Img markers, nested dicts) plus the
    RLDS flags."""
    tree = rlds_steps(steps, T)
    spec = {"steps": tfds.features.Dataset(_feature(tree, T))}
    episode = {"steps": [_step_value(tree, t) for t in range(T)]}
    if metadata is not None:
        spec["episode_metadata"] = tfds.features.FeaturesDict({k: tfds.features.Text() for k in metadata})
        episode["episode_metadata"] = metadata
    builder = tfds.dataset_builders.AdhocBuilder(
        name=name,
        version=version,
        features=tfds.features.FeaturesDict(spec),
        split_datasets={"train": [(f"episode_{i}", episode) for i in range(episodes)]},
        data_dir=str(root),
        disable_shuffling=True,
    )
    with contextlib.redirect_stdout(io.StringIO()):
        builder.download_and_prepare()
    return root / name / version


def read_trajectories(path: Path, steps_layout: dict) -> tf.data.Dataset:
    """The episodes of the dataset at `path` as trajectories: each episode's steps stacked on a time axis, the
    episode metadata (if any) under "episode_metadata"; image features stay encoded (T,) tf.string."""
    builder = tfds.builder_from_directory(str(path))
    skip = _skip_image_decoding(steps_layout)
    decoders = {"steps": skip} if skip else None
    ds = builder.as_dataset(split="train", decoders=decoders, shuffle_files=False)

    def stack(episode: dict) -> dict:
        traj = dict(tf.data.experimental.get_single_element(episode["steps"].batch(10**6)))
        if "episode_metadata" in episode:
            traj["episode_metadata"] = episode["episode_metadata"]
        return traj

    return ds.map(stack)


def pixel_codes(encoded: np.ndarray) -> list[int]:
    """(T,) encoded PNG bytes -> the pixel value of each image (checking the image is uniform)."""
    codes = []
    for png in encoded:
        image = tf.io.decode_png(png).numpy()
        assert image.shape == (IMAGE_SIDE, IMAGE_SIDE, 3)
        assert (image == image.flat[0]).all()
        codes.append(int(image.flat[0]))
    return codes
