"""Bad data in the stream: an error that names the dataset and the problem, or a counted, logged skip.

`on_bad_data` = "error" stops at the first NaN/inf action or mis-sized image with one message; "skip" drops
the trajectory (or frame) and counts it per dataset and reason, and the batch iterator logs the counts as they
grow.

Unlabelled episodes (no instruction at any step, as many of real BridgeData V2's) are not bad data: as OpenVLA,
they count in a dataset's statistics and size, and `drop_unlabelled` leaves them out of everything a model is
trained or scored on, counted under UNLABELLED whatever `on_bad_data` says.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from mosvla_jax.data.damaged_files import data_loss_error
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError

log = logging.getLogger(__name__)
POLICIES = ("error", "skip")
REASONS = ("non-finite action", "unexpected image size")
UNLABELLED = "unlabelled"  # not a bad-data reason: left out of training and scoring under either policy


class SkipCounter:
    """Per-(dataset, reason) counts of skipped trajectories/frames, kept in tf.Variables so that tf.data
    functions can update them."""

    def __init__(self) -> None:
        self._counts: dict[tuple[str, str], tf.Variable] = {}
        self._logged: dict[tuple[str, str], int] = {}

    def variable(self, dataset: str, reason: str) -> tf.Variable:
        """The counter of `reason` for `dataset` (created on first use)."""
        key = (dataset, reason)
        if key not in self._counts:
            # the tf stubs accept only a Tensor as initial_value; tf.Variable converts Python numbers too
            self._counts[key] = tf.Variable(0, dtype=tf.int64, trainable=False)  # pyright: ignore[reportArgumentType]
        return self._counts[key]

    def counts(self) -> dict[tuple[str, str], int]:
        """{(dataset, reason): number skipped so far}."""
        return {k: int(v.numpy()) for k, v in self._counts.items()}

    def log_new(self) -> None:
        """Log every count that grew since the last call (unlabelled episodes at info level: they are expected)."""
        for key, count in self.counts().items():
            if count <= self._logged.get(key, 0):
                continue
            if key[1] == UNLABELLED:
                log.info("left out %d unlabelled trajectories of dataset %s so far (no instruction)", count, key[0])
            else:
                kind = "frames" if key[1] == REASONS[1] else "trajectories"
                log.warning("skipped %d %s of dataset %s so far (%s)", count, kind, key[0], key[1])
            self._logged[key] = count


def check_policy(policy: str) -> str:
    """Return `policy` if it is "error" or "skip"; raise ValueError naming the config field otherwise."""
    if policy not in POLICIES:
        raise ValueError(f"config.data.on_bad_data={policy!r}; use one of {POLICIES}")
    return policy


def validate_trajectories(
    trajectories: tf.data.Dataset, dataset: str, policy: str, counter: SkipCounter
) -> tf.data.Dataset:
    """Check every standardised trajectory for non-finite actions/proprio. "error": the iterator raises
    InvalidArgumentError whose message names the dataset and problem (the batch iterator turns it into
    InvalidInputError); "skip": such trajectories are dropped and counted."""
    check_policy(policy)

    def finite(t: dict) -> tf.Tensor:
        return tf.logical_and(
            tf.reduce_all(tf.math.is_finite(t["action"])), tf.reduce_all(tf.math.is_finite(t["proprio"]))
        )

    if policy == "error":

        def check(t: dict) -> dict:
            message = (
                f"dataset {dataset!r}: an episode has NaN/inf actions or proprio; "
                "fix the data or set config.data.on_bad_data='skip'"
            )
            with tf.control_dependencies([tf.debugging.Assert(finite(t), [message])]):
                return {k: tf.identity(v) if isinstance(v, tf.Tensor) else v for k, v in t.items()}

        return trajectories.map(check, num_parallel_calls=tf.data.AUTOTUNE)

    nonfinite = counter.variable(dataset, REASONS[0])

    def keep(t: dict) -> tf.Tensor:
        ok = finite(t)
        nonfinite.assign_add(tf.cast(tf.logical_not(ok), tf.int64))
        return ok

    return trajectories.filter(keep)


def drop_unlabelled(trajectories: tf.data.Dataset, dataset: str, counter: SkipCounter) -> tf.data.Dataset:
    """Keep the trajectories whose instruction is non-empty at some step (OpenVLA's skip_unlabeled), counting
    the others under (dataset, UNLABELLED). Applied after the statistics pass, which sees every episode."""
    left_out = counter.variable(dataset, UNLABELLED)

    def labelled(t: dict) -> tf.Tensor:
        has_instruction = tf.reduce_any(tf.strings.length(t["instruction"]) > 0)
        left_out.assign_add(tf.cast(tf.logical_not(has_instruction), tf.int64))
        return has_instruction

    return trajectories.filter(labelled)


def check_image_sizes(
    frames: tf.data.Dataset,
    names: Sequence[str],
    expected: Sequence[tuple[int, int] | None],
    policy: str,
    counter: SkipCounter,
) -> tf.data.Dataset:
    """Frames whose decoded image size (key "raw_shape", (3,) int32) differs from the (H, W) that features.json
    declares for their dataset (`expected[dataset_id]`; None = not declared, unchecked) fail or are skipped and
    counted. Absent cameras (raw_shape 0) pass."""
    check_policy(policy)
    table = np.asarray([size if size is not None else (-1, -1) for size in expected], np.int32)
    want = tf.constant(table.reshape(-1, 2))

    def ok(frame: dict) -> tf.Tensor:
        size = tf.gather(want, frame["dataset_id"])
        unchecked = tf.equal(size[0], -1)
        absent = tf.equal(frame["raw_shape"][0], 0)
        return tf.reduce_any(tf.stack([unchecked, absent, tf.reduce_all(tf.equal(frame["raw_shape"][:2], size))]))

    if policy == "error":

        def check(frame: dict) -> dict:
            message = [
                "an image's size differs from what features.json declares: dataset",
                tf.gather(tf.constant(list(names)), frame["dataset_id"]),
                "declared (H, W)",
                tf.gather(want, frame["dataset_id"]),
                "got",
                frame["raw_shape"],
                "- fix the data or set config.data.on_bad_data='skip'",
            ]
            with tf.control_dependencies([tf.debugging.Assert(ok(frame), message, summarize=8)]):
                return dict(frame, image=tf.identity(frame["image"]))

        return frames.map(check, num_parallel_calls=tf.data.AUTOTUNE)
    variables = [counter.variable(name, REASONS[1]) for name in names]

    def keep(frame: dict) -> tf.Tensor:
        bad = tf.cast(tf.logical_not(ok(frame)), tf.int64)
        updates = [
            v.assign_add(tf.where(tf.equal(frame["dataset_id"], i), bad, tf.constant(0, tf.int64)))
            for i, v in enumerate(variables)
        ]
        with tf.control_dependencies(updates):
            return tf.equal(bad, 0)

    return frames.filter(keep)


def pipeline_error(error: Exception) -> InvalidInputError:
    """Turn a tf.debugging.Assert failure raised while iterating a pipeline into one InvalidInputError carrying
    just the human message (TF wraps it in graph and op context)."""
    text = str(getattr(error, "message", error)).replace("\\'", "'")
    for pattern in (r"(dataset .*?on_bad_data='skip')", r"(an image's size differs.*?on_bad_data='skip')"):
        match = re.search(pattern, text, re.S)
        if match:
            return InvalidInputError(" ".join(match.group(1).split()))
    return InvalidInputError(text.strip().splitlines()[0])


def numpy_items(dataset: tf.data.Dataset, source: tuple[str, Sequence[str]] | None = None) -> Iterator[Any]:
    """Iterate `dataset` as numpy; a bad-data assertion raised inside tf.data comes out as one InvalidInputError
    (`pipeline_error`), and so does a damaged file, named when `source` = (data_dir, dataset names) says where
    the dataset's files are (`damaged_files.data_loss_error`)."""
    try:
        yield from dataset.as_numpy_iterator()
    except tf.errors.InvalidArgumentError as error:
        raise pipeline_error(error) from None
    except tf.errors.DataLossError as error:
        raise data_loss_error(error, *(source or ("", []))) from None
