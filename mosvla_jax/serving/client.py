"""A robot's side of the policy server: the same verbs as methods, numpy in and out.

client = PolicyClient("ws://127.0.0.1:8765")
info = client.hello()                                        # action_dim, image_size, datasets, model_id
adapted = client.adapt(images, "pick up the cup", actions)   # {"skill_id", "relative_residual", ...}
action = client.act(image, "pick up the cup", adapted["skill_id"])   # (action_dim,) float32
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from websockets.sync.client import ClientConnection, connect

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.serving.protocol import DEFAULT_MAX_MESSAGE_BYTES, decode, encode


class ServerError(InvalidInputError):
    """The server answered a request with an error (its message says what and what to do)."""


class PolicyClient:
    """One connection to a PolicyServer; `token` is sent with every request when the server asks for one."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 30.0):
        self.url, self.token, self.timeout_s = url, token, timeout_s
        self._connection: ClientConnection = connect(url, max_size=2 * DEFAULT_MAX_MESSAGE_BYTES, compression=None)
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
        message = {"verb": verb, "id": request_id, **fields}
        if self.token is not None:
            message["token"] = self.token
        self._connection.send(encode(message))
        answer = decode(self._connection.recv(timeout=self.timeout_s), max_bytes=2 * DEFAULT_MAX_MESSAGE_BYTES)
        if not answer.get("ok") and answer.get("id") in (None, request_id):  # None: the request did not parse
            raise ServerError(str(answer.get("error")))
        if answer.get("id") != request_id:
            raise ServerError(f"the server answered request {answer.get('id')!r}, not {request_id}")
        return {k: v for k, v in answer.items() if k not in ("ok", "id")}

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
        fields: dict[str, Any] = {
            "images": np.asarray(images),
            "instruction": instruction,
            "actions": np.asarray(actions, np.float32),
        }
        if statistics is not None:
            fields["statistics"] = statistics
        return self.request("adapt", **fields)

    def act(self, image: np.ndarray, instruction: str, skill: str) -> np.ndarray:
        """The action (d_a,) float32 for one camera image (H, W, 3) uint8 with a skill id or dataset name."""
        return np.asarray(self.request("act", image=np.asarray(image), instruction=instruction, skill=skill)["action"])
