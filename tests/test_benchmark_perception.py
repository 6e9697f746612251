"""benchmarks/perception.py: the direction error between predicted and expert xy moves."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.perception import direction_errors


@settings(max_examples=50, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-179.0, 179.0), st.floats(0.1, 3.0), st.floats(0.1, 3.0))
def test_direction_error_is_the_rotation_between_the_moves(heading, turn_deg, length_a, length_b):
    """A move turned by `turn_deg` (and scaled) is off by |turn_deg| degrees, whatever its heading and length."""
    expert = length_a * np.array([[np.cos(heading), np.sin(heading)]])
    turned = heading + np.deg2rad(turn_deg)
    predicted = length_b * np.array([[np.cos(turned), np.sin(turned)]])
    np.testing.assert_allclose(direction_errors(predicted, expert), [abs(turn_deg)], atol=1e-6)
    np.testing.assert_allclose(direction_errors(expert, predicted), [abs(turn_deg)], atol=1e-6)


def test_random_directions_are_off_by_90_degrees_in_the_median():
    """The chance level the benchmark's readme quotes: uniformly random moves have a median error of 90."""
    rng = np.random.default_rng(0)
    angles = rng.uniform(-np.pi, np.pi, (2, 20000))
    moves = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    assert abs(np.median(direction_errors(moves[0], moves[1])) - 90) < 2
