"""A robot's side of the policy server: the same verbs as methods, numpy in and out.

client = PolicyClient("ws://127.0.0.1:8765")
info = client.hello()                                        # action_dim, image_size, datasets, model_id
adapted = client.adapt(images, "pick up the cup", actions)   # {"skill_id", "relative_residual", ...}
action = client.act(image, "pick up the cup", adapted["skill_id"])   # (action_dim,) float32

AsyncPolicyClient has the same verbs as coroutines, for robot stacks (or a fleet of robots) on one asyncio loop:
`async with await AsyncPolicyClient.connect(url) as client: action = await client.act(...)`.
"""

from __future__ import annotations

import asyncio
import itertools
from typing import Any

import numpy as np
from websockets.asyncio.client import ClientConnection as AsyncConnection
from websockets.asyncio.client import connect as async_connect
from websockets.sync.client import ClientConnection, connect

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.serving.protocol import DEFAULT_MAX_MESSAGE_BYTES, decode, encode


class ServerError(InvalidInputError):
    """The server answered a request with an error (its message says what and what to do)."""


MAX_REPLY_BYTES = 2 * DEFAULT_MAX_MESSAGE_BYTES


def request_message(verb: str, request_id: int, token: str | None, fields: dict[str, Any]) -> bytes:
    """The msgpack bytes of one request: its verb, id, the token where one is set, and its fields."""
    message = {"verb": verb, "id": request_id, **fields}
    if token is not None:
        message["token"] = token
    return encode(message)


def reply_fields(data: Any, request_id: int) -> dict[str, Any]:
    """The fields of the reply `data` to request `request_id` (without "ok" and "id"); raises ServerError with
    the server's message for an error reply, or when the reply answers another request."""
    answer = decode(data, max_bytes=MAX_REPLY_BYTES)
    if not answer.get("ok") and answer.get("id") in (None, request_id):  # None: the request did not parse
        raise ServerError(str(answer.get("error")))
    if answer.get("id") != request_id:
        raise ServerError(f"the server answered request {answer.get('id')!r}, not {request_id}")
    return {k: v for k, v in answer.items() if k not in ("ok", "id")}


def adapt_fields(images: np.ndarray, instruction: str, actions: np.ndarray, statistics: str | None) -> dict:
    """The fields of an adapt request (arrays as numpy, actions float32)."""
    fields: dict[str, Any] = {
        "images": np.asarray(images),
        "instruction": instruction,
        "actions": np.asarray(actions, np.float32),
    }
    if statistics is not None:
        fields["statistics"] = statistics
    return fields


class PolicyClient:
    """One connection to a PolicyServer; `token` is sent with every request when the server asks for one."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 30.0):
        self.url, self.token, self.timeout_s = url, token, timeout_s
        self._connection: ClientConnection = connect(url, max_size=MAX_REPLY_BYTES, compression=None)
        self._ids = itertools.count()

    def close(self) -> None:
        """Close the connection."""
        self._connection.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def request(self, verb: str, **fields: Any) -> dict[str, Any]:
        """Send one request and return the reply's fields; raises ServerError with the server's message."""
        request_id = next(self._ids)
        self._connection.send(request_message(verb, request_id, self.token, fields))
        return reply_fields(self._connection.recv(timeout=self.timeout_s), request_id)

    def hello(self) -> dict[str, Any]:
        """The server's metadata: model_id, method, action_dim, num_basis, image_size, datasets, ..."""
        return self.request("hello")

    def health(self) -> dict[str, Any]:
        """{"status": "ok", "skills": number stored, "batches": forwards run}."""
        return self.request("health")

    def adapt(
        self, images: np.ndarray, instruction: str, actions: np.ndarray, statistics: str | None = None
    ) -> dict[str, Any]:
        """Adapt from one demonstration: images (T, H, W, 3) uint8 and actions (T, d_a) in the robot's units.
        Returns {"skill_id", "relative_residual", "unexplained", "samples", "forward_s", "solve_s"}."""
        return self.request("adapt", **adapt_fields(images, instruction, actions, statistics))

    def act(self, image: np.ndarray, instruction: str, skill: str) -> np.ndarray:
        """The action (d_a,) float32 for one camera image (H, W, 3) uint8 with a skill id or dataset name."""
        return np.asarray(self.request("act", image=np.asarray(image), instruction=instruction, skill=skill)["action"])


class AsyncPolicyClient:
    """One connection to a PolicyServer for asyncio code: PolicyClient's verbs as coroutines. Open it with
    `await AsyncPolicyClient.connect(url, token)`; one request at a time per client (a robot waits for its
    action), many clients on one loop."""

    def __init__(self, connection: AsyncConnection, token: str | None = None, timeout_s: float = 30.0):
        """Wrap an open websockets connection (use `connect`)."""
        self._connection, self.token, self.timeout_s = connection, token, timeout_s
        self._ids = itertools.count()

    @classmethod
    async def connect(cls, url: str, token: str | None = None, timeout_s: float = 30.0) -> AsyncPolicyClient:
        """Open a connection to the server at `url`."""
        return cls(await async_connect(url, max_size=MAX_REPLY_BYTES, compression=None), token, timeout_s)

    async def close(self) -> None:
        """Close the connection."""
        await self._connection.close()

    async def __aenter__(self) -> AsyncPolicyClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.close()

    async def request(self, verb: str, **fields: Any) -> dict[str, Any]:
        """Send one request and return the reply's fields; raises ServerError with the server's message."""
        request_id = next(self._ids)
        await self._connection.send(request_message(verb, request_id, self.token, fields))
        async with asyncio.timeout(self.timeout_s):
            return reply_fields(await self._connection.recv(), request_id)

    async def hello(self) -> dict[str, Any]:
        """As PolicyClient.hello."""
        return await self.request("hello")

    async def health(self) -> dict[str, Any]:
        """As PolicyClient.health."""
        return await self.request("health")

    async def adapt(
        self, images: np.ndarray, instruction: str, actions: np.ndarray, statistics: str | None = None
    ) -> dict[str, Any]:
        """As PolicyClient.adapt."""
        return await self.request("adapt", **adapt_fields(images, instruction, actions, statistics))

    async def act(self, image: np.ndarray, instruction: str, skill: str) -> np.ndarray:
        """As PolicyClient.act: the action (d_a,) float32."""
        reply = await self.request("act", image=np.asarray(image), instruction=instruction, skill=skill)
        return np.asarray(reply["action"])
