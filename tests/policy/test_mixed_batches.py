"""Rows that differ in everything a row can differ in, acted in one forward, each equal to that row acted alone.

A batch whose rows all share an instruction or statistics cannot tell "each row its own" from "every row the
first row's"; these batches can: every row draws its own image, instruction, skill (coefficients) and, for a
model that normalises, its own action statistics, and the batch is forwarded unpadded, padded, and in several
smaller forwards.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mosvla_jax import MoSVLAPolicy, Skill
from tests.mixed_rows import INSTRUCTIONS, random_statistics

pytestmark = [
    pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning"),
    pytest.mark.slow,  # a dozen batches, each forwarded whole, padded and row by row
]


@pytest.fixture(scope="module")
def policy(trained_runs):
    return MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])


def _rows(policy: MoSVLAPolicy, seed: int, count: int, normalising: bool):
    rng = np.random.default_rng(seed)
    size = policy.image_size * int(rng.integers(1, 3))  # camera frames at the model's size or twice it
    images = rng.integers(0, 256, (count, size, size, 3), dtype=np.uint8)
    instructions = [INSTRUCTIONS[int(i)] for i in rng.integers(0, len(INSTRUCTIONS), count)]
    skills = []
    for _ in range(count):
        coefficients = (
            policy.coefficients[int(rng.integers(len(policy.datasets)))] + rng.normal(0, 0.3, policy.num_basis)
        ).astype(np.float32)
        statistics = random_statistics(rng, policy.action_dim) if normalising else None
        skills.append(Skill(model_id=policy.model_id, coefficients=coefficients, action_statistics=statistics))
    return images, instructions, skills


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2**16),
    count=st.integers(2, 7),
    normalising=st.booleans(),
    forward_batch=st.sampled_from([3, 64]),
)
def test_each_row_of_a_mixed_batch_is_that_row_acted_alone(policy, seed, count, normalising, forward_batch):
    run = policy.run
    was = bool(run.config.data.normalize_actions)
    run.config.data.normalize_actions = normalising
    try:
        batched = MoSVLAPolicy(run, policy.encoder, forward_batch)
        images, instructions, skills = _rows(policy, seed, count, normalising)
        together = batched.act(images, instructions, skills)
        assert together.shape == (count, policy.action_dim)
        for row in range(count):
            alone = policy.act(images[row : row + 1], instructions[row : row + 1], skills[row])
            np.testing.assert_allclose(together[row], alone[0], rtol=1e-5, atol=1e-5)
        # the closed loop's call: coefficients and statistics per row, padded to a fixed shape
        padded = batched.act_with_coefficients(
            images,
            instructions,
            np.stack([s.coefficients for s in skills]),
            [s.action_statistics for s in skills],
            pad_to=8,
        )
        np.testing.assert_allclose(padded, together, rtol=1e-5, atol=1e-5)
        basis = batched.basis_outputs(images, instructions)
        for row in range(count):
            alone = policy.basis_outputs(images[row : row + 1], instructions[row : row + 1])
            np.testing.assert_allclose(basis[row], alone[0], rtol=1e-5, atol=1e-5)
    finally:
        run.config.data.normalize_actions = was
