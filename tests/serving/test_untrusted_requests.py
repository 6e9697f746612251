"""The policy server against requests it must not trust, through the live server: an oversized camera image
refused from its header while another robot is served, tokens compared as UTF-8 bytes (a non-ASCII one works,
a bad one is "unauthorised", checked before anything is decoded), a bad skill file skipped with one warning, an
error inside a batched forward answered to its own request only, no traceback in the log for any of these,
and no Server header (no versions) on /healthz."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
import tracemalloc
import urllib.request
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.serving.client import PolicyClient, ServerError
from mosvla_jax.serving.protocol import decode, encode, max_message_bytes_for_model
from mosvla_jax.serving.server import PolicyServer, ServerThread

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::mosvla_jax.policy.policy.PoorFitWarning")]
TOKEN = "clé-🔑-s3cret"  # not ASCII: hmac.compare_digest refuses such str, so it is compared as UTF-8 bytes


def _no_tracebacks(caplog: pytest.LogCaptureFixture) -> None:
    assert not [record for record in caplog.records if record.exc_info], caplog.text
    assert "Traceback" not in caplog.text
    assert not [r for r in caplog.records if r.name.startswith("mosvla_jax") and r.levelno > logging.DEBUG]


def _act(image: np.ndarray, instruction: str, skill: str, request_id: int = 0, **extra: Any) -> bytes:
    fields = {"verb": "act", "image": image, "instruction": instruction, "skill": skill, "id": request_id}
    return encode(fields | extra)


def test_an_oversized_image_is_refused_at_once_while_another_robot_is_served(served, policy, frames, caplog):
    """The issue's request: act with a 1 x 40,000,000 x 3 image (120 MB, then under the 128 MB message limit, no
    token) once made the server allocate 15 GB for 71 s while every robot waited. The message limit now comes
    from the model (8 MiB for its 32 px): that message is not read at all (websockets closes the connection,
    code 1009, at the frame's header); the largest image a message can carry gets an error reply naming the image
    limit and the fix; all the while another robot's acts are answered with the right actions; an image within
    the limit (hello says it) is served."""
    caplog.set_level(logging.DEBUG, logger="mosvla_jax")
    name, instruction = policy.datasets[0], frames.instructions[0]
    with PolicyClient(served.url) as client:
        info = client.hello()
    assert (info["max_image_side"], info["max_image_pixels"]) == (16 * 32, 64 * 32**2)
    assert info["max_message_bytes"] == max_message_bytes_for_model(32) == 8 * 2**20
    huge = _act(np.zeros((1, 40_000_000, 3), np.uint8), instruction, name, 7)
    largest = _act(np.zeros((1, (info["max_message_bytes"] - 4096) // 3, 3), np.uint8), instruction, name, 8)
    assert len(huge) > 2 * info["max_message_bytes"]
    assert len(largest) <= info["max_message_bytes"]
    answers: dict[str, Any] = {}

    def oversized_robot() -> None:
        with connect(served.url, max_size=None, compression=None) as raw:
            with contextlib.suppress(ConnectionClosed):  # the server may close before all 120 MB are sent
                raw.send(huge)
            with pytest.raises(ConnectionClosed) as closed:
                raw.recv(timeout=120)
            answers["huge"] = closed.value.rcvd
        with connect(served.url, max_size=None, compression=None) as raw:
            raw.send(largest)
            answers["largest"] = decode(raw.recv(timeout=120))

    sender = threading.Thread(target=oversized_robot)
    sender.start()
    with PolicyClient(served.url, timeout_s=60) as other:
        for step in range(5):
            np.testing.assert_allclose(
                other.act(frames.images[step], instruction, name),
                policy.act(frames.images[step : step + 1], [instruction], name)[0],
                atol=1e-6,
            )
    sender.join(timeout=120)
    assert answers["huge"] is not None
    assert answers["huge"].code == 1009  # "message too big", decided from the frame's header
    answer = answers["largest"]
    assert (answer["ok"], answer["id"]) == (False, 8)
    assert "pixels is over this server's limit of 512 pixels a side" in answer["error"]
    assert "resize it on the robot" in answer["error"]
    with PolicyClient(served.url) as client:
        wide = np.zeros((8, 512, 3), np.uint8)  # within the limit: at most 512 a side, 65536 pixels
        assert client.act(wide, instruction, name).shape == (7,)
        with pytest.raises(ServerError, match="8 x 513 pixels is over"):
            client.act(np.zeros((8, 513, 3), np.uint8), instruction, name)
    _no_tracebacks(caplog)


def test_refusals_are_decided_before_anything_is_decoded(policy, tmp_path):
    """answer() on an act with a 12-MB oversized image, and on a 12-MB adapt without the token or with a wrong
    one, allocates under 1 MB (msgpack's buffer for the reply is 256 KB): the image limit and the token are read
    from the envelope alone."""
    # a message limit above the 12 MB (the model's own, 8 MiB, would refuse them by their size alone)
    server = PolicyServer(policy, tmp_path / "skills", token=TOKEN, max_message_bytes=32 * 2**20)
    images = np.zeros((4, 1000, 1000, 3), np.uint8)  # 12 MB of frames of 1000 x 1000, over 65536 pixels
    demo = {"verb": "adapt", "images": images, "actions": np.zeros((4, 7), np.float32), "instruction": "go"}
    cases = {
        "unauthorised": [encode(demo), encode(demo | {"token": "clé"}), encode(demo | {"token": 12})],
        "over this server's limit": [encode(demo | {"token": TOKEN})],
    }
    loop = asyncio.new_event_loop()
    try:
        for expected, messages in cases.items():
            for message in messages:
                tracemalloc.start()
                try:
                    answer = loop.run_until_complete(server.answer(message))
                    peak = tracemalloc.get_traced_memory()[1]
                finally:
                    tracemalloc.stop()
                assert expected in decode(answer)["error"]
                assert peak < 2**20, (expected, peak)  # decoding the frames would take 12 MB, twice
    finally:
        loop.close()


def test_a_non_ascii_token_works_and_a_bad_one_is_unauthorised_without_a_traceback(policy, frames, tmp_path, caplog):
    """A server token that is not ASCII: its clients are served; a wrong token (non-ASCII too), none, and one
    that is not text (a number, bytes, a list, a map) each get an "unauthorised" error reply, the connection
    stays usable, and nothing is logged above debug level (no traceback per request)."""
    caplog.set_level(logging.DEBUG, logger="mosvla_jax")
    running = ServerThread(PolicyServer(policy, tmp_path / "skills", token=TOKEN))
    try:
        with PolicyClient(running.url, token=TOKEN) as client:
            assert client.hello()["model_id"] == policy.model_id
            name = policy.datasets[0]
            assert client.act(frames.images[0], frames.instructions[0], name).shape == (7,)
        for token in ("clé-🔑-s3cre", "é" * 10, "", None):
            with PolicyClient(running.url, token=token) as stranger, pytest.raises(ServerError, match="unauthorised"):
                stranger.hello()
        with connect(running.url) as raw:
            for request_id, token in enumerate([12, b"\xff\xfe", ["clé"], {"t": TOKEN}, TOKEN.encode()]):
                raw.send(encode({"verb": "hello", "id": request_id, "token": token}))
                answer = decode(raw.recv(timeout=30))
                assert (answer["ok"], answer["id"]) == (False, request_id)
                assert answer["error"].startswith("unauthorised")
            raw.send(encode({"verb": "health", "id": 99, "token": TOKEN}))
            assert decode(raw.recv(timeout=30))["status"] == "ok"
    finally:
        running.stop()
    _no_tracebacks(caplog)
    with pytest.raises(InvalidInputError, match="valid UTF-8"):  # an environment variable of other bytes
        PolicyServer(policy, tmp_path / "skills", token="s3cret\udcff")


def test_one_bad_skill_file_is_skipped_with_one_warning(policy, frames, tmp_path, caplog):
    """A skills folder with one good skill, one whose coefficients are not numbers and one that is not JSON: the
    server starts, serves the good skill, and logs one warning line (no traceback) naming each bad file."""
    rows = np.flatnonzero(frames.episode_ids == 0)
    images, instruction = frames.images[rows], frames.instructions[frames.prompt_ids[rows[0]]]
    first = ServerThread(PolicyServer(policy, tmp_path / "skills"))
    try:
        with PolicyClient(first.url) as client:
            skill_id = client.adapt(images, instruction, frames.actions[rows])["skill_id"]
            before = client.act(images[1], instruction, skill_id)
    finally:
        first.stop()
    record = json.loads((tmp_path / "skills" / f"{skill_id}.json").read_text())
    record["coefficients"] = ["not", "numbers", *record["coefficients"][2:]]
    (tmp_path / "skills" / "00000000000000aa.json").write_text(json.dumps(record))
    (tmp_path / "skills" / "00000000000000bb.json").write_text("{not json")
    caplog.set_level(logging.DEBUG, logger="mosvla_jax")
    second = ServerThread(PolicyServer(policy, tmp_path / "skills"))
    try:
        with PolicyClient(second.url) as client:
            assert client.health()["skills"] == 1
            np.testing.assert_array_equal(client.act(images[1], instruction, skill_id), before)
            with pytest.raises(ServerError, match="unknown skill id"):
                client.act(images[1], instruction, "00000000000000aa")
    finally:
        second.stop()
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING and r.name.startswith("mosvla_jax.serving")]
    assert len(warnings) == 2, caplog.text
    for warning, name in zip(warnings, ("00000000000000aa.json", "00000000000000bb.json"), strict=True):
        assert f"not serving skill file {name}" in warning.getMessage()
        assert "\n" not in warning.getMessage()
    assert not [r for r in caplog.records if r.exc_info]


class _DivergedError(InvalidInputError):
    """As the policy's NonFiniteActionError: the batch's bad rows, and its actions (the other rows usable)."""

    def __init__(self, message: str, rows: list[int], actions: np.ndarray):
        super().__init__(message)
        self.rows, self.actions = rows, actions


class _DivergingPolicy:
    """The tests' policy, but a row whose instruction is "diverge" gets NaN actions, refused as the policy's
    NonFiniteActionError does (an InvalidInputError naming the rows, holding the batch's actions)."""

    def __init__(self, policy: Any):
        self._policy = policy

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)

    def act(self, images: Any, instructions: list[str], skill: Any = None) -> np.ndarray:
        actions = self._policy.act(images, instructions, skill)
        rows = [row for row, text in enumerate(instructions) if text == "diverge"]
        if rows:
            actions[rows] = np.nan
            raise _DivergedError(f"the model's actions for row(s) {rows} of {len(actions)} are NaN/inf", rows, actions)
        return actions


def test_an_error_inside_a_batched_forward_is_an_error_reply_for_its_request_only(policy, frames, tmp_path, caplog):
    """Two robots in one forward (300-ms window, both active), one of whose actions is NaN: that robot gets an
    error reply naming it, the other its right action from the same forward, and the log holds no traceback."""
    caplog.set_level(logging.DEBUG, logger="mosvla_jax")
    running = ServerThread(PolicyServer(_DivergingPolicy(policy), tmp_path / "skills", max_wait_ms=300.0, max_batch=2))
    try:
        running.server.warm_up(frames.images.shape[1:3])
        name, image = policy.datasets[0], frames.images[3]
        results: dict[int, Any] = {}
        barrier = threading.Barrier(2)

        def robot(index: int, instruction: str) -> None:
            with PolicyClient(running.url, timeout_s=60) as client:
                client.act(image, frames.instructions[0], name)  # now active: the batch waits for it
                barrier.wait()
                try:
                    results[index] = client.act(image, instruction, name)
                except ServerError as error:
                    results[index] = error

        threads = [
            threading.Thread(target=robot, args=(0, frames.instructions[0])),
            threading.Thread(target=robot, args=(1, "diverge")),
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120)
        assert running.server.batcher.stats.largest == 2
        np.testing.assert_allclose(
            results[0], policy.act(image[None], [frames.instructions[0]], name)[0], rtol=1e-5, atol=1e-6
        )
        assert isinstance(results[1], ServerError)
        assert "are NaN/inf" in str(results[1])
        assert not str(results[1]).startswith("internal error")
    finally:
        running.stop()
    _no_tracebacks(caplog)


def test_healthz_and_the_handshake_carry_no_server_header(served):
    """websockets adds "Server: Python/x websockets/y" by default; this server sends no Server header at all."""
    with urllib.request.urlopen(served.url.replace("ws://", "http://") + "/healthz", timeout=10) as response:
        assert (response.status, response.read()) == (200, b"ok\n")
        assert response.headers.get("Server") is None
    with connect(served.url) as raw:
        assert raw.response is not None
        assert "Server" not in raw.response.headers
