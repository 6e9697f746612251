"""Slow clients cost the others nothing: one that sends requests and never reads its replies, one that stops
halfway through a message, and the bound on how many requests of one connection are answered at once."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from websockets.frames import Frame, Opcode
from websockets.sync.client import connect

from mosvla_jax import MoSVLAPolicy
from mosvla_jax.serving.client import PolicyClient
from mosvla_jax.serving.protocol import decode, encode
from mosvla_jax.serving.server import PolicyServer, ServerThread

pytestmark = pytest.mark.slow


def _act(image: np.ndarray, instruction: str, skill: str, request_id: int) -> bytes:
    return encode({"verb": "act", "image": image, "instruction": instruction, "skill": skill, "id": request_id})


def _served_correctly(url: str, policy: MoSVLAPolicy, frames, steps: int) -> None:
    name, instruction = policy.datasets[0], frames.instructions[0]
    with PolicyClient(url, timeout_s=60) as client:
        for step in range(steps):
            np.testing.assert_allclose(
                client.act(frames.images[step], instruction, name),
                policy.act(frames.images[step : step + 1], [instruction], name)[0],
                atol=1e-6,
            )


def test_a_client_that_never_reads_its_replies_does_not_hold_up_the_others(policy, frames, tmp_path):
    """40 act requests from a connection that reads nothing (its receive queue holds one message) while another
    robot acts 10 times and gets the right actions; afterwards every one of the 40 replies is there, in order."""
    running = ServerThread(PolicyServer(policy, tmp_path / "skills", max_in_flight=4))
    try:
        name, instruction = policy.datasets[0], frames.instructions[0]
        with connect(running.url, max_queue=1) as deaf:
            for request_id in range(40):
                deaf.send(_act(frames.images[request_id % 8], instruction, name, request_id))
            _served_correctly(running.url, policy, frames, 10)
            replies = [decode(deaf.recv(timeout=60)) for _ in range(40)]
        assert [r["id"] for r in replies] == list(range(40))
        assert all(r["ok"] for r in replies)
    finally:
        running.stop()


def test_a_client_stuck_halfway_through_a_message_does_not_hold_up_the_others(policy, frames, tmp_path):
    """A robot that acted (so batches count it as active) and then sent half of its next act frame and stopped:
    another robot is served correctly, and the stuck one's connection still answers once the frame is done."""
    running = ServerThread(PolicyServer(policy, tmp_path / "skills", max_wait_ms=5.0))
    try:
        name, instruction = policy.datasets[0], frames.instructions[0]
        with connect(running.url) as stuck:
            stuck.send(_act(frames.images[0], instruction, name, 0))
            assert decode(stuck.recv(timeout=60))["ok"]
            frame = Frame(Opcode.BINARY, _act(frames.images[1], instruction, name, 1)).serialize(mask=True)
            stuck.socket.sendall(frame[: len(frame) // 2])
            _served_correctly(running.url, policy, frames, 10)
            stuck.socket.sendall(frame[len(frame) // 2 :])
            answer = decode(stuck.recv(timeout=60))
        assert (answer["ok"], answer["id"]) == (True, 1)
        np.testing.assert_allclose(answer["action"], policy.act(frames.images[1:2], [instruction], name)[0], atol=1e-6)
    finally:
        running.stop()


def test_one_connection_has_at_most_max_in_flight_requests_answered_at_once(policy, tmp_path):
    """Ten requests sent at once on one connection to a server whose every answer takes 50 ms: at most
    max_in_flight (3) are being answered at any moment, and all ten are answered."""
    server = PolicyServer(policy, tmp_path / "skills", max_in_flight=3)
    answering, most = [0], [0]
    plain_answer = server._answer  # what the connection loop calls: (reply, refused)

    async def slow_answer(message, client):
        answering[0] += 1
        most[0] = max(most[0], answering[0])
        await asyncio.sleep(0.05)
        try:
            return await plain_answer(message, client)
        finally:
            answering[0] -= 1

    server._answer = slow_answer  # type: ignore[method-assign]
    running = ServerThread(server)
    try:
        with connect(running.url) as raw:
            for request_id in range(10):
                raw.send(encode({"verb": "health", "id": request_id}))
            replies = [decode(raw.recv(timeout=60)) for _ in range(10)]
        assert sorted(r["id"] for r in replies) == list(range(10))
        assert most[0] == 3
    finally:
        running.stop()
