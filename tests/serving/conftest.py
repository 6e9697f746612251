"""The serving tests' policy: the tests' short MoS-VLA run, and the training frames of one held-out lab."""

from __future__ import annotations

import pytest

from mosvla_jax import MoSVLAPolicy
from mosvla_jax.data.loading import load_split

LAB = "heldout_rot45"


@pytest.fixture(scope="module")
def policy(trained_runs) -> MoSVLAPolicy:
    return MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])


@pytest.fixture(scope="module")
def frames(policy):
    return load_split(policy.config, [LAB], "train")[0]
