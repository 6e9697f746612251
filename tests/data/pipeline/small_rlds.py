"""Write small RLDS datasets in the generated-lab layout with hand-made episodes, for pipeline tests."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np

from mosvla_jax.data.tf_setup import tfds
from mosvla_jax.data.world.generate import FINGERPRINT_FILE, VERSION


def features(image_shape: tuple) -> tfds.features.FeaturesDict:
    """Generated-lab features with a configurable image shape (None sides allowed)."""
    f = tfds.features
    return f.FeaturesDict(
        {
            "steps": f.Dataset(
                {
                    "observation": f.FeaturesDict(
                        {
                            "image": f.Image(shape=image_shape, dtype=np.uint8, encoding_format="png"),
                            "state": f.Tensor(shape=(7,), dtype=np.float32),
                        }
                    ),
                    "action": f.Tensor(shape=(7,), dtype=np.float32),
                    "language_instruction": f.Text(),
                    "is_first": f.Scalar(dtype=np.bool_),
                    "is_last": f.Scalar(dtype=np.bool_),
                    "is_terminal": f.Scalar(dtype=np.bool_),
                }
            )
        }
    )


def episode(actions: np.ndarray, instruction: str, image_side: int = 8, seed: int = 0) -> dict:
    """One episode: T steps with the given (T, 7) actions, random images of image_side pixels."""
    rng = np.random.default_rng(seed)
    T = len(actions)
    return {
        "steps": [
            {
                "observation": {
                    "image": rng.integers(0, 256, (image_side, image_side, 3), dtype=np.uint8),
                    "state": np.zeros(7, np.float32),
                },
                "action": np.asarray(actions[t], np.float32),
                "language_instruction": instruction,
                "is_first": t == 0,
                "is_last": t == T - 1,
                "is_terminal": t == T - 1,
            }
            for t in range(T)
        ]
    }


def write_dataset(
    data_dir: Path,
    name: str,
    splits: dict[str, list[dict]],
    image_shape: tuple = (8, 8, 3),
    declare_image_shape: tuple | None = None,
) -> Path:
    """Write `splits` ({"train": [episode, ...], ...}) as an RLDS dataset `data_dir/name/1.0.0` with the
    generated-lab marker. `declare_image_shape` rewrites the image shape features.json declares afterwards
    (to simulate data whose images do not have the declared size)."""
    builder = tfds.dataset_builders.AdhocBuilder(
        name=name,
        version=VERSION,
        features=features(image_shape),
        data_dir=str(data_dir),
        split_datasets={s: [(f"{s}_{i}", e) for i, e in enumerate(eps)] for s, eps in splits.items()},
    )
    with contextlib.redirect_stdout(io.StringIO()):
        builder.download_and_prepare()
    root = Path(data_dir) / name / VERSION
    (root / FINGERPRINT_FILE).write_text("{}")
    if declare_image_shape is not None:
        spec = json.loads((root / "features.json").read_text())
        image = spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]["features"][
            "observation"
        ]["featuresDict"]["features"]["image"]
        image["image"]["shape"]["dimensions"] = [str(d) for d in declare_image_shape]
        (root / "features.json").write_text(json.dumps(spec))
    return root
