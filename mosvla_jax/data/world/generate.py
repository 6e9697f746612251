"""Generate the embedded default dataset: one real RLDS/TFDS dataset per lab setting, train and val splits.

    python -m mosvla_jax.data.world.generate --config configs/tiny.py

The output is a pure function of `config.data.generator` and each lab's parameters. A lab whose dataset is
already on disk with the same parameters is left alone; one whose parameters changed is rewritten. Each lab
is written to a temporary folder and moved into place only when complete, so nothing half-written is left.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import shutil
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from ml_collections import ConfigDict
from tqdm import tqdm

from mosvla_jax import file_digest
from mosvla_jax.data.damaged_files import is_truncated, tfrecord_files
from mosvla_jax.data.prompts import TOKENIZER_FILE, train_prompt_tokenizer
from mosvla_jax.data.tf_setup import tfds
from mosvla_jax.data.world.scene import ACTION_DIM, COLORS, TASKS, Episode, rollout
from mosvla_jax.errors import InvalidInputError

VERSION = "1.0.0"
GENERATOR_REVISION = 5  # bump when a code change alters the generated data, so stale labs are rewritten
FINGERPRINT_FILE = "generation.json"


def episode_features(image_size: int) -> tfds.features.FeaturesDict:
    """The RLDS feature spec of a generated dataset (the layout of BridgeData-style OXE datasets)."""
    f = tfds.features
    return f.FeaturesDict(
        {
            "steps": f.Dataset(
                {
                    "observation": f.FeaturesDict(
                        {
                            "image": f.Image(
                                shape=(image_size, image_size, 3),
                                dtype=np.uint8,
                                encoding_format="png",
                                doc="Top-down RGB camera.",
                            ),
                            "state": f.Tensor(
                                shape=(7,),
                                dtype=np.float32,
                                doc="Gripper x, y, z, 3 zeros (no rotation), open (1) / closed (0).",
                            ),
                        }
                    ),
                    "action": f.Tensor(
                        shape=(ACTION_DIM,),
                        dtype=np.float32,
                        doc="dx, dy, dz, droll, dpitch, dyaw, gripper, in the lab's convention.",
                    ),
                    "language_instruction": f.Text(),
                    "is_first": f.Scalar(dtype=np.bool_),
                    "is_last": f.Scalar(dtype=np.bool_),
                    "is_terminal": f.Scalar(dtype=np.bool_),
                    "reward": f.Scalar(dtype=np.float32),
                    "discount": f.Scalar(dtype=np.float32),
                }
            ),
            "episode_metadata": f.FeaturesDict({"episode_id": f.Scalar(dtype=np.int32), "lab": f.Text()}),
        }
    )


def _rlds_episode(episode: Episode, episode_id: int, lab_name: str) -> dict:
    """Turn an Episode into the nested dict the feature spec encodes."""
    T = len(episode.actions)
    steps = [
        {
            "observation": {"image": episode.images[t], "state": episode.states[t]},
            "action": episode.actions[t],
            "language_instruction": episode.instruction,
            "is_first": t == 0,
            "is_last": t == T - 1,
            "is_terminal": t == T - 1,
            "reward": float(t == T - 1),
            "discount": 1.0,
        }
        for t in range(T)
    ]
    return {"steps": steps, "episode_metadata": {"episode_id": episode_id, "lab": lab_name}}


def lab_fingerprint(name: str, lab: ConfigDict, generator: ConfigDict, image_size: int) -> str:
    """A hash of everything that determines a lab's generated data (changes => the lab is regenerated)."""
    payload = json.dumps(
        {
            "name": name,
            "lab": lab.to_dict(),
            "generator": generator.to_dict(),
            "image_size": image_size,
            "version": VERSION,
            "revision": GENERATOR_REVISION,
        },
        sort_keys=True,
        default=list,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def lab_episodes(name: str, lab: ConfigDict, generator: ConfigDict, image_size: int, split: str) -> list[Episode]:
    """Roll out one split of one lab. The seed mixes the generator seed, the lab name and the split, so adding a
    lab leaves the others' data unchanged."""
    count = generator.train_episodes if split == "train" else generator.val_episodes
    seed = [generator.seed, zlib.crc32(name.encode()), zlib.crc32(split.encode())]
    rng = np.random.default_rng(seed)
    return [rollout(rng, lab, generator, image_size) for _ in range(count)]


def _write_lab(name: str, lab: ConfigDict, data_config: ConfigDict, fingerprint: str, data_dir: Path) -> None:
    """Write one lab's RLDS dataset to `data_dir/name/VERSION` atomically."""
    splits = {
        split: lab_episodes(name, lab, data_config.generator, data_config.image_size, split)
        for split in ("train", "val")
    }
    description = f"mosvla_jax generated lab '{name}': {json.dumps(lab.to_dict(), default=list)}"
    write_rlds_dataset(name, lab, splits, data_config.image_size, fingerprint, data_dir, description)


def write_rlds_dataset(
    name: str,
    settings: ConfigDict,
    splits: dict[str, list[Episode]],
    image_size: int,
    fingerprint: str,
    data_dir: Path,
    description: str,
    facts: dict[str, Any] | None = None,
) -> None:
    """Write episodes as the RLDS/TFDS dataset `data_dir/name/VERSION`, atomically, with its fingerprint.

    Args:
      settings: the dataset's settings (recorded beside the fingerprint); splits: {split: episodes}, each
        Episode's images (T, image_size, image_size, 3) uint8, states (T, 7) and actions (T, 7); facts: more
        JSON fields for its generation.json (written before the digest, which then covers them).
    A temporary folder is built and moved into place only when complete, so nothing half-written is left.
    """
    with tempfile.TemporaryDirectory(dir=data_dir, prefix=f".tmp_{name}_") as tmp:
        builder = tfds.dataset_builders.AdhocBuilder(
            name=name,
            version=VERSION,
            features=episode_features(image_size),
            split_datasets={
                split: [(f"{split}_{i}", _rlds_episode(e, i, name)) for i, e in enumerate(eps)]
                for split, eps in splits.items()
            },
            data_dir=tmp,
            disable_shuffling=True,  # keep episodes in generation order
            description=description,
        )
        with contextlib.redirect_stdout(io.StringIO()):  # tfds prints "Downloading and preparing ..."
            builder.download_and_prepare()
        built = Path(tmp) / name / VERSION
        record = {"fingerprint": fingerprint, "lab": settings.to_dict(), **(facts or {})}
        (built / FINGERPRINT_FILE).write_text(json.dumps(record, default=list, indent=1))
        file_digest.write_digest(built, {"fingerprint": fingerprint})  # what `stale_reason` checks
        target = data_dir / name / VERSION
        if target.exists():
            shutil.rmtree(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        built.rename(target)


def stale_reason(data_dir: Path, name: str, fingerprint: str) -> str | None:
    """Why `data_dir/name` must be (re)generated: missing, written with another fingerprint, or damaged (a
    generation.json that is not JSON or holds no fingerprint; a file that differs from the digest written with it;
    for data written before digests, a tfrecord file cut inside a record, the check a training run makes when
    TensorFlow reports lost data). None when it is intact; the reasons of damage start with "damaged"."""
    folder = data_dir / name / VERSION
    marker = folder / FINGERPRINT_FILE
    if not marker.exists():
        return "not generated yet"
    try:
        record = json.loads(marker.read_bytes().decode("utf-8"))
    except OSError as error:
        return f"damaged: its {FINGERPRINT_FILE} cannot be read ({error.strerror or error})"
    except (ValueError, RecursionError):  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        return f"damaged: its {FINGERPRINT_FILE} is not JSON"
    if not isinstance(record, dict) or not isinstance(record.get("fingerprint"), str):
        return f"damaged: its {FINGERPRINT_FILE} holds no fingerprint"
    if record["fingerprint"] != fingerprint:
        return "its settings changed"
    try:
        file_digest.verify_digest(folder)
    except FileNotFoundError:
        truncated = [path.name for path in tfrecord_files(data_dir, name) if is_truncated(path)]
        return f"damaged: {truncated[0]} is truncated" if truncated else None
    except (file_digest.DigestMismatchError, OSError) as error:
        return f"damaged: {error}"
    return None


def is_generated(data_dir: Path, name: str, fingerprint: str) -> bool:
    """True if `data_dir/name` holds a complete, intact generated dataset with this fingerprint."""
    return stale_reason(data_dir, name, fingerprint) is None


def generate_default_dataset(data_config: ConfigDict, data_dir: str | Path | None = None) -> list[str]:
    """Generate every lab of `data_config.datasets` that is missing or stale under `data_dir`.

    Args:
      data_config: `config.data` (labs, generator, image_size, data_dir).
      data_dir: overrides `data_config.data_dir`.
    Also writes the prompt tokenizer `data_dir/tokenizer.model`.

    Returns:
      The names of the labs that were (re)written; empty when everything was up to date.
    """
    simulated = sorted(n for n, lab in data_config.datasets.items() if lab.get("simulator", ""))
    if simulated:
        raise InvalidInputError(
            f"config.data.datasets names simulator settings ({simulated[:4]}...), not generated-world labs; "
            "write them with `python -m mosvla_jax.sim.robosuite.generate --config ...`"
        )
    real = sorted(n for n, lab in data_config.datasets.items() if "rotation_deg" not in lab)
    if real:
        raise InvalidInputError(
            f"config.data.datasets names datasets that are not generated labs ({real[:4]}...): they "
            "are real RLDS datasets; point config.data.data_dir at their TFDS data_dir instead"
        )
    root = Path(data_dir or data_config.data_dir)
    root.mkdir(parents=True, exist_ok=True)
    todo = []
    for name, lab in sorted(data_config.datasets.items()):
        fingerprint = lab_fingerprint(name, lab, data_config.generator, data_config.image_size)
        reason = stale_reason(root, name, fingerprint)
        if reason is not None:
            if reason.startswith("damaged"):
                print(f"regenerating lab {name!r} in {str(root)!r}: {reason}")
            todo.append((name, lab, fingerprint))
    for name, lab, fingerprint in tqdm(todo, desc="generating labs", unit="lab", disable=not todo):
        _write_lab(name, lab, data_config, fingerprint, root)
    write_tokenizer(root, data_config.tokenizer_vocab_size)
    return [name for name, _, _ in todo]


def write_tokenizer(data_dir: Path, vocab_size: int, instructions: list[str] | None = None) -> Path:
    """Write `data_dir/tokenizer.model`, a BPE model of the prompts of `instructions` (default: the generated
    world's), unless an identical one exists."""
    instructions = instructions or [t.format(color=c) for t in TASKS for c in COLORS]
    model = train_prompt_tokenizer(instructions, vocab_size)
    path = data_dir / TOKENIZER_FILE
    if not path.exists() or path.read_bytes() != model:
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(model)
        tmp.rename(path)
    return path


def main() -> None:
    """CLI: generate the default dataset of a config (`--config configs/tiny.py`)."""
    from absl import app, flags
    from ml_collections import config_flags

    from mosvla_jax.cli import parse_flags, run_main

    config_flags.DEFINE_config_file("config", "configs/tiny.py", "Config file with a `data` section.")
    flags.DEFINE_string("data_dir", None, "Where to write the datasets (default: config.data.data_dir).")

    def run(argv: list[str]) -> None:
        del argv
        from mosvla_jax.training.config_checks import validate_generator_config

        config = flags.FLAGS.config
        validate_generator_config(config)
        start = time.time()
        written = generate_default_dataset(config.data, flags.FLAGS.data_dir)
        root = flags.FLAGS.data_dir or config.data.data_dir
        if written:
            print(f"generated {len(written)} lab datasets in {root} ({time.time() - start:.1f} s)")
        else:
            print(f"default dataset up to date in {root}")

    app.run(run_main(run), flags_parser=parse_flags)


if __name__ == "__main__":
    main()
