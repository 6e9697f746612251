"""The serving tests' policy: the tests' short MoS-VLA run, the training frames of one held-out lab, and a server
of that policy on loopback."""

from __future__ import annotations

import pytest

from mosvla_jax import MoSVLAPolicy
from mosvla_jax.data.loading import load_split
from mosvla_jax.serving.server import PolicyServer, ServerThread

LAB = "heldout_rot45"


@pytest.fixture(scope="module")
def policy(trained_runs) -> MoSVLAPolicy:
    return MoSVLAPolicy.load(trained_runs["mos_vla"]["workdir"])


@pytest.fixture(scope="module")
def frames(policy):
    return load_split(policy.config, [LAB], "train")[0]


@pytest.fixture
def served(policy, tmp_path):
    """A PolicyServer of `policy` (skills in tmp_path / "skills", no token) listening on a free loopback port."""
    running = ServerThread(PolicyServer(policy, tmp_path / "skills", max_wait_ms=5.0))
    yield running
    running.stop()
