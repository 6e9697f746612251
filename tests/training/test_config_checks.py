"""Every config value is checked before any data is read or any directory is written; garbage in any field is
one InvalidInputError naming it (the CLIs print it as one line with exit status 2), never another exception."""

from __future__ import annotations

import json
import re

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from ml_collections import ConfigDict

from configs.openvla_7b import get_config as openvla_config
from configs.oxe_magic_soup import get_config as oxe_config
from configs.tiny import get_config
from mosvla_jax.errors import InvalidInputError
from mosvla_jax.training.config_changes import flatten
from mosvla_jax.training.config_checks import validate_against_devices, validate_config, validate_generator_config
from mosvla_jax.training.loop import train

BAD_VALUES = [
    ("train.steps", 0),
    ("train.steps", -5),
    ("train.batch_size", 0),
    ("calibration.every", 0),
    ("train.checkpoint_every", 0),
    ("train.log_every", -1),
    ("calibration.buffer_size", 0),
    ("model.head.num_basis", 0),
    ("train.keep_checkpoints", 0),
    ("data.source", "bogus"),
    ("calibration.solver", "simplex"),
    ("calibration.samples", "latest"),
    ("calibration.max_age", 0),
    ("calibration.stagger", 0),
    ("train.learning_rate", float("nan")),
    ("train.learning_rate", 0.0),
    ("model.llm.heads", 3),
    ("model.vision.dino.patch_size", 5),
    ("eval.fit", "ridge"),
    ("data.on_bad_data", "ignore"),
    ("mesh.data", 0),
    ("seed", -1),
    ("model.dtype", "float16"),
]


def _set(config: ConfigDict, field: str, value) -> None:
    *path, leaf = field.split(".")
    node = config
    for part in path:
        node = node[part]
    node[leaf] = value


@pytest.mark.parametrize(("field", "value"), BAD_VALUES)
def test_a_bad_value_is_named(field, value):
    config = get_config()
    _set(config, field, value)
    with pytest.raises(InvalidInputError, match=re.escape(f"config.{field}")):
        validate_config(config)


@pytest.mark.parametrize("make", [get_config, lambda: get_config("baseline"), openvla_config, oxe_config])
def test_the_shipped_configs_pass(make):
    validate_config(make())


@pytest.mark.parametrize(("field", "value"), [("calibration.samples", "recent"), ("calibration.stagger", 2)])
def test_the_on_device_calibration_refuses_the_cheaper_schemes(field, value):
    config = get_config()
    config.calibration.solver, config.calibration.on_device = "irls", True
    _set(config, field, value)
    with pytest.raises(InvalidInputError, match="set on_device off for the cheaper schemes"):
        validate_config(config)


def test_checks_come_before_data_and_directories(tmp_path):
    config = get_config()
    config.data.data_dir, config.workdir = str(tmp_path / "no_data"), str(tmp_path / "no_run")
    config.train.batch_size = -4
    with pytest.raises(InvalidInputError, match=r"config.train.batch_size=-4"):
        train(config)
    assert not (tmp_path / "no_run").exists()


def test_the_batch_must_split_over_devices_and_processes():
    config = get_config()
    config.train.batch_size = 6
    with pytest.raises(InvalidInputError, match="not divisible by the 4 devices"):
        validate_against_devices(config, 4, 1)
    with pytest.raises(InvalidInputError, match="does not split over 4 processes"):
        validate_against_devices(config, 2, 4)
    validate_against_devices(config, 2, 2)


def test_the_host_calibration_needs_a_training_dataset_per_process():
    """The host calibration splits the training datasets over the processes (d % P): with more processes than
    training datasets one process would host none, which once failed with an IndexError at the first
    calibration; it is refused before any data, naming both counts and two ways out."""
    config = get_config()
    training = sum(not bool(entry.held_out) for entry in config.data.datasets.values())
    config.train.batch_size = 2 * (training + 1) * 4
    with pytest.raises(InvalidInputError, match=rf"{training + 1} processes but {training} training datasets"):
        validate_against_devices(config, training + 1, training + 1)
    validate_against_devices(config, training, training)
    config.calibration.on_device = True  # the on-device calibration fits every dataset on every process
    validate_against_devices(config, training + 1, training + 1)
    baseline = get_config("baseline")
    baseline.train.batch_size = config.train.batch_size
    validate_against_devices(baseline, training + 1, training + 1)  # no coefficients to calibrate


def test_a_workdir_that_is_a_file_is_refused(tmp_path):
    config = get_config()
    (tmp_path / "file").write_text("x")
    for workdir in (tmp_path / "file", tmp_path / "file" / "below"):
        config.workdir = str(workdir)
        with pytest.raises(InvalidInputError, match="is a file"):
            validate_config(config)


FIELDS = sorted(flatten(json.loads(get_config().to_json())))
GARBAGE = st.one_of(
    st.integers(-3, 3),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(),
    st.booleans(),
    st.none(),
    st.tuples(st.integers(-2, 2)),
    st.sampled_from(["", "-1", "nan"]),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(FIELDS), value=GARBAGE)
def test_garbage_in_any_field_is_refused_or_accepted_never_a_crash(field, value):
    """The property the CLIs rely on: assigning any value (as a --config flag does) and validating raises only
    TypeError (the flag parser's refusal of another type, exit 2) or InvalidInputError (exit 2), or passes."""
    config = get_config()
    try:
        _set(config, field, value)
    except (TypeError, ValueError, KeyError):  # ml_collections refuses a value of another type
        return
    try:
        validate_config(config)
    except InvalidInputError as error:
        message = str(error)
    else:
        return
    assert "config." in message


GENERATOR_FIELDS = sorted(f for f in FIELDS if f.startswith(("data.generator.", "data.datasets.", "data.image_size")))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(field=st.sampled_from(GENERATOR_FIELDS), value=GARBAGE)
def test_garbage_for_the_generator_is_refused_or_accepted_never_a_crash(field, value):
    config = get_config()
    try:
        _set(config, field, value)
    except (TypeError, ValueError, KeyError):
        return
    try:
        validate_generator_config(config)
    except InvalidInputError as error:
        message = str(error)
    else:
        return
    assert "config." in message


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("data.generator.train_episodes", 0),
        ("data.generator.distractors", 3),
        ("data.datasets.lab_rot000_g10.gain", 0.0),
        ("data.generator.camera", "side"),
        ("data.generator.execution_noise", -0.1),
        ("data.generator.camera_height", float("nan")),
    ],
)
def test_a_bad_generator_value_is_named(field, value):
    config = get_config()
    _set(config, field, value)
    with pytest.raises(InvalidInputError, match=re.escape(f"config.{field}")):
        validate_generator_config(config)
    validate_generator_config(get_config())
