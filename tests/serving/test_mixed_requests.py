"""Robots whose requests differ in everything a request can differ in, batched into shared forwards: each robot's
reply is the action of its own request acted alone."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mosvla_jax import Skill
from mosvla_jax.serving.batcher import ActBatcher
from tests.mixed_rows import INSTRUCTIONS, random_statistics

pytestmark = pytest.mark.slow  # several batches, each checked row by row against the policy


def _requests(policy, seed: int, count: int, normalising: bool):
    """`count` (image, instruction, skill) requests, each drawn on its own (skills: a training dataset's name or
    a Skill with its own coefficients and, for a normalising model, its own statistics)."""
    rng = np.random.default_rng(seed)
    requests = []
    for _ in range(count):
        image = rng.integers(0, 256, (policy.image_size, policy.image_size, 3), dtype=np.uint8)
        instruction = INSTRUCTIONS[int(rng.integers(len(INSTRUCTIONS)))]
        if rng.random() < 0.3:
            skill: Skill | str = policy.datasets[int(rng.integers(len(policy.datasets)))]
        else:
            coefficients = policy.coefficients[int(rng.integers(len(policy.datasets)))] + rng.normal(
                0, 0.3, policy.num_basis
            )
            statistics = random_statistics(rng, policy.action_dim) if normalising else None
            skill = Skill(policy.model_id, coefficients.astype(np.float32), action_statistics=statistics)
        requests.append((image, instruction, skill))
    return requests


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**16), count=st.integers(2, 9), normalising=st.booleans())
def test_each_robot_gets_the_action_of_its_own_request(policy, seed, count, normalising):
    was = bool(policy.run.config.data.normalize_actions)
    policy.run.config.data.normalize_actions = normalising
    try:
        requests = _requests(policy, seed, count, normalising)

        async def serve() -> tuple[list[np.ndarray], int]:
            batcher = ActBatcher(policy.act, max_batch=8, max_wait_s=0.5)
            replies = await asyncio.gather(
                *(batcher.act(image, text, skill, client=i) for i, (image, text, skill) in enumerate(requests))
            )
            await batcher.close()
            return list(replies), batcher.stats.batches

        replies, batches = asyncio.run(serve())
        assert batches <= -(-count // 8) + 1  # the requests shared forwards
        for (image, text, skill), reply in zip(requests, replies, strict=True):
            alone = policy.act(image[None], [text], skill)[0]
            np.testing.assert_allclose(reply, alone, rtol=1e-5, atol=1e-5)
    finally:
        policy.run.config.data.normalize_actions = was
