"""train.learning_rate schedule: linear warm-up, then constant (the paper's), optionally a linear decay to 0."""

import numpy as np
from ml_collections import ConfigDict

from mosvla_jax.training.state import learning_rate_schedule


def _train(decay: int) -> ConfigDict:
    return ConfigDict(dict(learning_rate=1e-3, warmup_steps=10, steps=100, lr_decay_steps=decay))


def test_warm_up_then_constant():
    schedule = learning_rate_schedule(_train(0))
    np.testing.assert_allclose(
        [float(schedule(s)) for s in (0, 5, 10, 50, 99)], [0, 5e-4, 1e-3, 1e-3, 1e-3], rtol=1e-6, atol=1e-12
    )


def test_linear_decay_over_the_last_steps():
    schedule = learning_rate_schedule(_train(40))  # constant to step 60, then 1e-3 * (100 - s) / 40
    np.testing.assert_allclose(
        [float(schedule(s)) for s in (10, 59, 60, 80, 99)], [1e-3, 1e-3, 1e-3, 5e-4, 2.5e-5], rtol=1e-5, atol=1e-12
    )


def test_a_decay_longer_than_the_run_starts_after_the_warm_up():
    schedule = learning_rate_schedule(_train(1000))
    assert float(schedule(10)) == np.float32(1e-3)
    np.testing.assert_allclose(float(schedule(55)), 1e-3 * 45 / 90, rtol=1e-5)
