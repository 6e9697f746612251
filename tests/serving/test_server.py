"""The policy server on loopback with the tests' short MoS-VLA run: every verb, skills kept over a restart,
malformed input answered without harm, two robots batched in one forward each with its own skill, and a client
that vanishes mid-request."""

from __future__ import annotations

import asyncio
import threading
import urllib.request

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from mosvla_jax.serving.client import AsyncPolicyClient, PolicyClient, ServerError
from mosvla_jax.serving.protocol import decode, encode
from mosvla_jax.serving.server import PolicyServer, ServerThread

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning")]


def _demo(frames, episode: int) -> tuple[np.ndarray, str, np.ndarray]:
    rows = np.flatnonzero(frames.episode_ids == episode)
    return frames.images[rows], frames.instructions[frames.prompt_ids[rows[0]]], frames.actions[rows]


def test_every_verb_round_trips(served, policy, frames):
    """hello's metadata, health (verb and HTTP), adapt's skill and diagnostics, act with the skill id and with a
    dataset name equal to the policy's own actions."""
    with PolicyClient(served.url) as client:
        info = client.hello()
        assert (info["model_id"], info["action_dim"], info["datasets"]) == (policy.model_id, 7, policy.datasets)
        assert info["image_size"] == policy.config.model.image_size
        assert client.health()["status"] == "ok"
        images, instruction, actions = _demo(frames, 0)
        adapted = client.adapt(images, instruction, actions)
        assert len(adapted["skill_id"]) == 16
        assert 0 <= adapted["relative_residual"] < 2
        skill = policy.adapt(images=images, instruction=instruction, actions=actions)
        np.testing.assert_allclose(
            client.act(images[0], instruction, adapted["skill_id"]),
            policy.act(images[:1], [instruction], skill)[0],
            rtol=1e-5,
            atol=1e-6,
        )
        name = policy.datasets[0]
        np.testing.assert_allclose(
            client.act(images[0], instruction, name), policy.act(images[:1], [instruction], name)[0], atol=1e-6
        )
        with pytest.raises(ServerError, match="unknown skill id"):
            client.act(images[0], instruction, "0123456789abcdef")
    http = served.url.replace("ws://", "http://") + "/healthz"
    with urllib.request.urlopen(http, timeout=10) as response:
        assert (response.status, response.read()) == (200, b"ok\n")


def test_the_asyncio_client_has_the_same_verbs_and_answers(served, frames):
    """AsyncPolicyClient on one loop: hello, adapt and act give what PolicyClient gets; an error reply raises."""
    images, instruction, actions = _demo(frames, 2)
    with PolicyClient(served.url) as sync:
        expected_id = sync.adapt(images, instruction, actions)["skill_id"]
        expected = sync.act(images[3], instruction, expected_id)

    async def go() -> tuple[dict, str, np.ndarray]:
        async with await AsyncPolicyClient.connect(served.url) as client:
            info = await client.hello()
            adapted = await client.adapt(images, instruction, actions)
            action = await client.act(images[3], instruction, adapted["skill_id"])
            with pytest.raises(ServerError, match="unknown skill id"):
                await client.act(images[3], instruction, "0123456789abcdef")
            return info, adapted["skill_id"], action

    info, skill_id, action = asyncio.run(go())
    assert info["action_dim"] == 7
    assert skill_id == expected_id  # the same demonstration: the same skill
    np.testing.assert_array_equal(action, expected)


def test_a_restart_keeps_the_skills(policy, frames, tmp_path):
    images, instruction, actions = _demo(frames, 1)
    first = ServerThread(PolicyServer(policy, tmp_path / "skills"))
    try:
        with PolicyClient(first.url) as client:
            skill_id = client.adapt(images, instruction, actions)["skill_id"]
            before = client.act(images[2], instruction, skill_id)
    finally:
        first.stop()
    second = ServerThread(PolicyServer(policy, tmp_path / "skills"))
    try:
        with PolicyClient(second.url) as client:
            assert client.health()["skills"] == 1
            np.testing.assert_array_equal(client.act(images[2], instruction, skill_id), before)
    finally:
        second.stop()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.binary(max_size=200)
    | st.builds(lambda m: encode(m), st.dictionaries(st.sampled_from(["verb", "image", "skill", "id"]), st.text()))
)
def test_malformed_messages_get_an_error_reply_and_the_server_goes_on(served, message):
    with connect(served.url) as raw:
        raw.send(message)
        answer = decode(raw.recv(timeout=30))
        assert answer["ok"] is False
        assert answer["error"]
        assert not answer["error"].startswith("internal error")  # the client's error, named as such
        raw.send("text, not msgpack")
        assert "binary frame" in decode(raw.recv(timeout=30))["error"]
    with PolicyClient(served.url) as client:
        assert client.health()["status"] == "ok"


def test_two_robots_share_one_forward_each_with_its_own_skill(policy, frames, tmp_path):
    """Two robots that act at once (each active since its first action) share one forward of 2 rows within
    the 300-ms window, and each gets its own skill's action: the one the policy computes for it alone."""
    running = ServerThread(PolicyServer(policy, tmp_path / "skills", max_wait_ms=300.0, max_batch=2))
    try:
        demos = [_demo(frames, e) for e in (0, 3)]
        with PolicyClient(running.url) as setup:
            ids = [setup.adapt(*demo)["skill_id"] for demo in demos]
        running.server.warm_up(demos[0][0].shape[1:3])  # no robot may sit out a compile: over 1 s is inactive
        image, instruction = demos[0][0][4], demos[0][1]
        results: dict[int, np.ndarray] = {}
        barrier = threading.Barrier(2)

        def robot(index: int) -> None:
            with PolicyClient(running.url) as client:
                client.act(image, instruction, ids[index])  # now an active robot, which batches wait for
                barrier.wait()
                results[index] = client.act(image, instruction, ids[index])

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120)
        assert running.server.batcher.stats.largest == 2
        skills = [running.server.skills.resolve(i) for i in ids]
        for index in range(2):
            alone = policy.act(image[None], [instruction], skills[index])[0]
            np.testing.assert_allclose(results[index], alone, rtol=1e-5, atol=1e-6)
        assert not np.allclose(results[0], results[1])
    finally:
        running.stop()


def test_a_client_that_vanishes_mid_request_does_not_disturb_the_others(served, policy, frames):
    images, instruction, _ = _demo(frames, 0)
    name = policy.datasets[0]
    leaving = connect(served.url)
    leaving.send(encode({"verb": "act", "image": images[0], "instruction": instruction, "skill": name, "id": 1}))
    leaving.close()
    with PolicyClient(served.url) as client:
        for step in range(3):
            np.testing.assert_allclose(
                client.act(images[step], instruction, name),
                policy.act(images[step : step + 1], [instruction], name)[0],
                atol=1e-6,
            )


def test_a_token_and_the_size_limit_are_enforced_per_request(policy, frames, tmp_path):
    """Without the token a request is refused (the connection stays usable); a demonstration over the message
    limit gets an error reply naming it and the next request is served; one over twice the limit is not read
    at all (websockets closes that connection, code 1009) and other robots are still served."""
    running = ServerThread(PolicyServer(policy, tmp_path / "skills", token="s3cret", max_message_bytes=40_000))
    try:
        with PolicyClient(running.url) as stranger, pytest.raises(ServerError, match="unauthorised"):
            stranger.hello()
        with PolicyClient(running.url, token="s3cret") as client:
            assert client.hello()["model_id"] == policy.model_id
            images, instruction, actions = _demo(frames, 0)
            assert 40_000 < len(encode({"images": images, "actions": actions})) < 80_000
            with pytest.raises(ServerError, match="over the server's limit of 40000 bytes"):
                client.adapt(images, instruction, actions)
            assert client.health()["status"] == "ok"
        with PolicyClient(running.url, token="s3cret") as flooding, pytest.raises(ConnectionClosedError, match="1009"):
            flooding.adapt(np.concatenate([images] * 3), instruction, np.concatenate([actions] * 3))
        with PolicyClient(running.url, token="s3cret") as client:
            assert client.health()["status"] == "ok"
    finally:
        running.stop()
