"""A copy of an RLDS dataset with some episodes' instructions blanked, as real BridgeData V2 has them: every
step's language_instruction empty and episode_metadata/has_language 0. The records are rewritten as parsed
tf.train.Examples, so the copy is read by the same TFDS builder files as the original."""

from __future__ import annotations

import shutil
from pathlib import Path

from mosvla_jax.data.tf_setup import tf


def blank_instructions(source: Path, target: Path, per_split: dict[str, int]) -> dict[str, list[int]]:
    """Copy the dataset folder `source` (<name>/<version>/) to `target`, blanking the instruction of the first
    `per_split[split]` episodes of every record file of that split (files named "<name>-<split>.tfrecord-*").

    Returns {split: indices of the blanked episodes in file order}.
    """
    shutil.copytree(source, target)
    blanked: dict[str, list[int]] = {}
    for split, count in per_split.items():
        blanked[split] = []
        for path in sorted(target.glob(f"*-{split}.tfrecord-*")):
            records = [r.numpy() for r in tf.data.TFRecordDataset(str(path))]
            with tf.io.TFRecordWriter(str(path)) as writer:
                for index, raw in enumerate(records):
                    example = tf.train.Example.FromString(raw)
                    if index < count:
                        features = example.features.feature
                        steps = len(features["steps/language_instruction"].bytes_list.value)
                        del features["steps/language_instruction"].bytes_list.value[:]
                        features["steps/language_instruction"].bytes_list.value.extend([b""] * steps)
                        if "episode_metadata/has_language" in features:
                            features["episode_metadata/has_language"].int64_list.value[:] = [0]
                        blanked[split].append(index)
                    writer.write(example.SerializeToString())
    return blanked
