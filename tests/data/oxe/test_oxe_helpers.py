"""Gripper helpers and quaternion -> Euler (property tests against references written here), and mixtures."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mosvla_jax.data.oxe import MIXTURES, epoch_length, mixture_probabilities
from mosvla_jax.data.oxe.gripper import (
    binarize_gripper_actions,
    clip_gripper_actions,
    invert_gripper_actions,
    rel2abs_gripper_actions,
)
from mosvla_jax.data.oxe.rotations import quaternion_to_euler
from mosvla_jax.data.tf_setup import tf
from mosvla_jax.errors import InvalidInputError
from tests.data.oxe.case_helpers import rpy_to_quaternion

signals = st.lists(st.sampled_from([-1.0, -0.5, -0.1, 0.0, 0.03, 0.1, 0.5, 0.96, 1.0, 2.0]), max_size=12)


def rel2abs_reference(values: list[float]) -> list[float]:
    events = [1.0 if v < -0.1 else 0.0 for v in values if v < -0.1 or v > 0.1]
    state = 1.0 - events[0] if events else 1.0
    out = []
    for v in values:
        state = 1.0 if v < -0.1 else 0.0 if v > 0.1 else state
        out.append(state)
    return out


def binarize_reference(values: list[float]) -> list[float]:
    out, upcoming = [], values[-1] if values else None
    for v in reversed(values):
        upcoming = 1.0 if v > 0.95 else 0.0 if v < 0.05 else upcoming
        out.append(upcoming)
    return out[::-1]


_GRAPHS: dict = {}


def run_graph(fn, values: list[float]) -> list[float]:
    """Call a helper inside tf.function (graph mode, traced once per helper) on a (T,) tensor of unknown length."""
    if fn not in _GRAPHS:
        _GRAPHS[fn] = tf.function(fn, input_signature=[tf.TensorSpec([None], tf.float32)])
    return _GRAPHS[fn](tf.constant(values, tf.float32, shape=[len(values)])).numpy().tolist()


def test_rel2abs_hand_cases():
    assert run_graph(rel2abs_gripper_actions, [0, 0.5, 0, -0.5, 0]) == [1, 0, 0, 1, 1]  # first event closes
    assert run_graph(rel2abs_gripper_actions, [0, -0.5, 0, 0.5]) == [0, 1, 1, 0]  # first event opens
    assert run_graph(rel2abs_gripper_actions, [0.0, 0.1, -0.1]) == [1, 1, 1]  # no event (thresholds are strict)
    assert run_graph(rel2abs_gripper_actions, []) == []


def test_binarize_hand_cases():
    # 0.5 takes the next decided value (0.97 -> 1); 0.3 and 0.2 take 0; trailing 0.6 and 0.7 take the last raw 0.7
    assert np.allclose(
        run_graph(binarize_gripper_actions, [1.0, 0.5, 0.97, 0.3, 0.2, 0.01, 0.6, 0.7]), [1, 1, 1, 0, 0, 0, 0.7, 0.7]
    )
    assert run_graph(binarize_gripper_actions, []) == []


@settings(max_examples=60, deadline=None)
@given(signals)
def test_rel2abs_is_binary_and_matches_reference(values):
    out = run_graph(rel2abs_gripper_actions, values)
    assert set(out) <= {0.0, 1.0}
    assert out == rel2abs_reference(values)


@settings(max_examples=60, deadline=None)
@given(signals)
def test_binarize_matches_reference_and_fixes_binary_signals(values):
    out = run_graph(binarize_gripper_actions, values)
    np.testing.assert_allclose(out, np.float32(binarize_reference(values)))
    binary = [1.0 if v > 0.5 else 0.0 for v in values]
    assert run_graph(binarize_gripper_actions, binary) == binary  # fixed points
    np.testing.assert_allclose(run_graph(binarize_gripper_actions, out), out)  # idempotent


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-3, 3, width=32), min_size=1, max_size=8))
def test_invert_is_an_involution_and_clip_bounds(values):
    x = tf.constant(values, tf.float32)
    np.testing.assert_allclose(invert_gripper_actions(invert_gripper_actions(x)).numpy(), values, atol=1e-6)
    clipped = clip_gripper_actions(x).numpy()
    assert clipped.min() >= 0
    assert clipped.max() <= 1
    np.testing.assert_allclose(invert_gripper_actions(x).numpy(), 1 - np.float32(values), atol=1e-6)


run_euler = tf.function(quaternion_to_euler, input_signature=[tf.TensorSpec([None, 4], tf.float32)])
angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)


@settings(max_examples=60, deadline=None)
@given(angles, st.floats(-math.pi / 2 + 1e-2, math.pi / 2 - 1e-2), angles)
def test_quaternion_to_euler_recovers_fixed_axis_angles(roll, pitch, yaw):
    q = rpy_to_quaternion(roll, pitch, yaw)
    for sign in (1.0, -1.0):  # q and -q are the same rotation
        got = run_euler(tf.constant(sign * q[None], tf.float32)).numpy()[0]
        np.testing.assert_allclose(got, [roll, pitch, yaw], atol=2e-3)


def test_quaternion_to_euler_known_values_and_gimbal_lock():
    identity = quaternion_to_euler(tf.constant([[0.0, 0.0, 0.0, 1.0]])).numpy()
    np.testing.assert_allclose(identity, [[0, 0, 0]], atol=1e-7)
    half = math.sqrt(0.5)
    about_z = quaternion_to_euler(tf.constant([[0.0, 0.0, half, half]])).numpy()  # +90 degrees about z
    np.testing.assert_allclose(about_z, [[0, 0, math.pi / 2]], atol=1e-6)
    # pitch +90 degrees with roll 0.3 and yaw 0.2: only roll - yaw is determined; yaw is reported as 0
    locked = quaternion_to_euler(tf.constant(rpy_to_quaternion(0.3, math.pi / 2, 0.2)[None], tf.float32)).numpy()
    np.testing.assert_allclose(locked, [[0.1, math.pi / 2, 0.0]], atol=2e-3)


def test_magic_soup_plus_weights_match_the_table():
    soup = MIXTURES["oxe_magic_soup_plus"]
    assert len(soup) == 27
    assert len({n for n, _ in soup}) == 27
    assert soup[0] == ("fractal20220817_data", 0.54087122203)
    assert soup[-1] == ("droid", 0.06)
    assert math.isclose(sum(w for _, w in soup), 31.03497585143, rel_tol=1e-12)
    minus = dict(MIXTURES["oxe_magic_soup_plus_minus"])
    assert len(minus) == 25
    assert minus["fractal20220817_data"] == 1.0
    assert "droid" not in minus
    assert "language_table" not in minus
    assert all(minus[n] == w for n, w in soup if n not in ("fractal20220817_data", "droid", "language_table"))


def test_mixture_probabilities_and_epoch_length_by_hand():
    weights = [("a", 1.0), ("b", 2.0), ("c", 0.5), ("a", 9.0)]  # the repeated "a" is dropped
    sizes = {"a": 100, "b": 50, "c": 400}
    # masses: a 100, b 100, c 200 -> total 400
    assert mixture_probabilities(weights, sizes) == {"a": 0.25, "b": 0.25, "c": 0.5}
    assert epoch_length(weights, sizes) == 400  # only "a" has weight exactly 1.0: 100 / 0.25
    assert epoch_length({"a": 1.0, "b": 1.0, "c": 2.0}, {"a": 10, "b": 30, "c": 5}) == 50  # max(10/.2, 30/.6)
    with pytest.raises(InvalidInputError):
        epoch_length({"a": 2.0}, {"a": 10})
    with pytest.raises(InvalidInputError, match="lacks"):
        mixture_probabilities({"a": 1.0, "z": 1.0}, {"a": 10})
