"""The policy server: one MoS-VLA serving many robots over websockets, each with its own one-shot skill.

    python -m mosvla_jax.serving --workdir runs/tiny/mos_vla              # ws://127.0.0.1:8765, skills in <run>/skills

Verbs (serving/protocol.py): "hello" (metadata), "health", "adapt" (one demonstration -> a skill id and its
diagnostics; the skill is written to disk and survives a restart) and "act" (one image, instruction and skill
id or training dataset name -> an action in the robot's units; concurrent requests share a forward). GET
/healthz answers 200 "ok" for process managers (no Server header: nothing about versions). Every request is
answered on its own: a malformed one gets an error reply, and neither it nor a slow or vanished client holds up
the others.

A request is read in this order (`answer`): its size; its top-level map walked without decoding (protocol.peek);
the token, compared as UTF-8 bytes; the camera images' declared shape against the limit the model's resolution
gives (protocol.ImageLimit); only then is anything decoded and are the fields checked. So neither a stranger nor
an oversized image costs the server more than walking the message's top level. Refused requests are logged at
debug level, one line each; an unexpected error is logged at most once every UNEXPECTED_LOG_INTERVAL_S.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import threading
import time
from http import HTTPStatus
from pathlib import Path
from typing import Any

import numpy as np
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request as HttpRequest
from websockets.http11 import Response

from mosvla_jax.errors import InvalidInputError
from mosvla_jax.policy.inputs import check_camera_images
from mosvla_jax.policy.policy import bucket
from mosvla_jax.serving.batcher import ActBatcher
from mosvla_jax.serving.protocol import (
    Envelope,
    ImageLimit,
    Request,
    error_reply,
    max_message_bytes_for_model,
    parse_request,
    peek,
    reply,
)
from mosvla_jax.serving.servable import ServablePolicy
from mosvla_jax.serving.skill_store import SkillStore

log = logging.getLogger(__name__)
HEALTH_PATH = "/healthz"
UNEXPECTED_LOG_INTERVAL_S = 10.0  # at most one log record (with its traceback) per this many seconds
# A connection whose requests keep being refused is read ever more slowly: after n refusals in a row the server
# waits REFUSAL_PAUSE_S * 2 ** (n - 1) seconds (at most MAX_REFUSAL_PAUSE_S) before it reads the next message.
# Reading a message costs the event loop ~5 ms per MB whatever it holds, so a client sending oversized images
# as fast as it can would otherwise take that time from every robot (benchmarks/README.md, "Policy server").
REFUSAL_PAUSE_S = 0.01
MAX_REFUSAL_PAUSE_S = 2.0
WARM_UP_INSTRUCTION = "go"  # short enough for any run's prompt length (prompts are padded to it: one shape)
IMAGE_FIELDS = {"act": ("image", 3), "adapt": ("images", 4)}  # each verb's camera images and their dims


class PolicyServer:
    """Serves `policy` (a MoSVLAPolicy, or a converted OpenVLA as a ServedOpenVLA) with the skills in `skills_dir`.

    token: when set, every request must carry it ("token"; any text, compared as UTF-8 bytes); max_message_bytes:
    the largest message decoded (default: protocol.max_message_bytes_for_model of the policy's image_size; a larger
    message gets an error reply, and websockets closes the connection, code 1009, on one over twice that);
    max_image_side / max_image_pixels: the largest camera image taken (default: ImageLimit.for_model of the
    policy's image_size, 16x its side and 64x its pixels; hello reports them); max_batch / max_wait_ms:
    act batching (`batching=False`: one forward per request); max_in_flight: requests of one connection being
    answered at once (beyond it the server stops reading that connection, so a client that sends without reading
    its replies is held back by TCP and costs the others nothing).
    """

    def __init__(
        self,
        policy: ServablePolicy,
        skills_dir: str | Path,
        *,
        token: str | None = None,
        max_message_bytes: int | None = None,
        max_image_side: int | None = None,
        max_image_pixels: int | None = None,
        max_batch: int = 32,
        max_wait_ms: float = 5.0,
        batching: bool = True,
        max_in_flight: int = 8,
    ):
        self.policy, self.token = policy, token
        self.max_message_bytes = int(max_message_bytes or max_message_bytes_for_model(int(policy.image_size)))
        self._token = None if token is None else _token_bytes(token)
        self.image_limit = ImageLimit.for_model(int(policy.image_size), max_image_side, max_image_pixels)
        self.max_in_flight = max_in_flight
        self._unexpected_logged_at, self._unexpected_unlogged = -float("inf"), 0
        self.skills = SkillStore(policy, skills_dir)
        max_batch = min(max_batch, policy.forward_batch)  # a batch is one forward
        self.batcher = ActBatcher(policy.act, max_batch, max_wait_ms / 1000.0, batching)

    def warm_up(self, image_shape: tuple[int, int] | None = None) -> int:
        """Compile the act forward of every batch size up to max_batch (so no robot waits on a compile), with
        camera images of `image_shape` (H, W) (default: the model's resolution). Returns the sizes run."""
        height, width = image_shape or (self.policy.image_size, self.policy.image_size)
        skill = self.policy.datasets[0]
        sizes = sorted({bucket(n, self.policy.forward_batch) for n in range(1, self.batcher.max_batch + 1)})
        for n in sizes:
            self.policy.act(np.zeros((n, height, width, 3), np.uint8), [WARM_UP_INSTRUCTION] * n, skill)
        return len(sizes)

    def hello(self) -> dict[str, Any]:
        """The metadata a client reads first."""
        return {
            "model_id": self.policy.model_id,
            "method": self.policy.method,
            "action_dim": self.policy.action_dim,
            "num_basis": self.policy.num_basis,
            "image_size": self.policy.image_size,
            "datasets": list(self.policy.datasets),
            "normalizes": bool(self.policy.normalizes),
            "max_message_bytes": self.max_message_bytes,
            "max_image_side": self.image_limit.max_side,
            "max_image_pixels": self.image_limit.max_pixels,
            "batching": self.batcher.max_batch > 1,
        }

    def authorise(self, envelope: Envelope) -> None:
        """Raise InvalidInputError ("unauthorised") unless the server has no token or the message's "token" is
        text whose UTF-8 bytes equal the server's (hmac.compare_digest). A token that is absent, not text, too
        long or not decodable is refused the same way; nothing else of the message is decoded."""
        if self._token is None:
            return
        try:
            token = envelope.field("token")
        except InvalidInputError:
            token = None
        if not isinstance(token, str) or not hmac.compare_digest(token.encode("utf-8", "surrogatepass"), self._token):
            raise InvalidInputError("unauthorised: the request's token does not match the server's")

    def check_images(self, envelope: Envelope) -> None:
        """Raise InvalidInputError when the verb's camera images (act: "image", adapt: "images") declare a shape
        beyond `image_limit`, read from the array header alone: before any of them is decoded or resized."""
        try:
            verb = envelope.field("verb")
        except InvalidInputError:
            return  # parse_request names the bad verb
        if isinstance(verb, str) and verb in IMAGE_FIELDS:
            self.image_limit.check(envelope, *IMAGE_FIELDS[verb])

    async def _dispatch(self, request: Request, client: Any = None) -> dict[str, Any]:
        fields = request.fields
        if request.verb == "hello":
            return self.hello()
        if request.verb == "health":
            return {"status": "ok", "skills": len(self.skills), "batches": self.batcher.stats.batches}
        if request.verb == "adapt":
            loop = asyncio.get_running_loop()
            skill = await loop.run_in_executor(
                None,
                lambda: self.policy.adapt(
                    images=fields["images"],
                    instruction=fields["instruction"],
                    actions=fields["actions"],
                    statistics=fields.get("statistics"),
                ),
            )
            return {
                "skill_id": self.skills.add(skill),
                "relative_residual": float(skill.relative_residual),
                "unexplained": float(skill.unexplained),
                "samples": int(skill.samples),
                "forward_s": float(skill.forward_s),
                "solve_s": float(skill.solve_s),
            }
        skill = self.skills.resolve(fields["skill"])
        image = fields["image"]
        check_camera_images(image[None], "field 'image'")  # refused here, before it can join a batch
        action = await self.batcher.act(image, fields["instruction"], skill, client)
        return {"action": action}

    async def answer(self, message: Any, client: Any = None) -> bytes:
        """The reply to one message from `client` (any key of the connection; never raises: problems become an
        error reply). Checks, in order: size and map (peek), id, token, camera image sizes; then decodes."""
        return (await self._answer(message, client))[0]

    async def _answer(self, message: Any, client: Any) -> tuple[bytes, bool]:
        """(the reply to `message`, whether the request was refused as the client's to fix)."""
        request_id = None
        try:
            envelope = peek(message, self.max_message_bytes)
            with contextlib.suppress(InvalidInputError):  # an id that does not decode (or is huge) is not echoed
                request_id = envelope.field("id")
            self.authorise(envelope)
            self.check_images(envelope)
            request = parse_request(envelope.decode())
            return reply(request_id, **await self._dispatch(request, client)), False
        except InvalidInputError as error:  # the client's to fix: its reply says what; one short line here
            log.debug("refused a request: %.200s", error)
            return error_reply(str(error), request_id), True
        except Exception as error:  # a bug must cost one reply, not the server (nor its log)
            self._log_unexpected(error)
            return error_reply(f"internal error: {type(error).__name__}: {error}", request_id), False

    def _log_unexpected(self, error: Exception) -> None:
        now = time.monotonic()
        if now - self._unexpected_logged_at < UNEXPECTED_LOG_INTERVAL_S:
            self._unexpected_unlogged += 1
            return
        unlogged, self._unexpected_logged_at, self._unexpected_unlogged = self._unexpected_unlogged, now, 0
        log.error(
            "a request failed unexpectedly: %s: %.300s (%d more since the last record)",
            type(error).__name__,
            error,
            unlogged,
            exc_info=error,
        )

    async def _connection(self, connection: ServerConnection) -> None:
        tasks: set[asyncio.Task] = set()
        in_flight = asyncio.Semaphore(self.max_in_flight)
        refused_in_a_row = 0

        async def respond(message: Any) -> None:
            nonlocal refused_in_a_row
            try:
                answer, refused = await self._answer(message, id(connection))
                refused_in_a_row = refused_in_a_row + 1 if refused else 0
                with contextlib.suppress(ConnectionClosed):  # the client went away; nothing else waits on this reply
                    await connection.send(answer)
            finally:
                in_flight.release()

        try:
            async for message in connection:  # each request is answered as soon as it is ready
                await in_flight.acquire()
                task = asyncio.create_task(respond(message))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
                await asyncio.sleep(0)  # a refusal is decided at once: let it count before the next read
                if refused_in_a_row:
                    await asyncio.sleep(refusal_pause_s(refused_in_a_row))
        except ConnectionClosed:
            pass
        self.batcher.forget(id(connection))
        for task in list(tasks):
            task.cancel()

    def _health(self, connection: ServerConnection, request: HttpRequest) -> Response | None:
        if request.path == HEALTH_PATH:
            return connection.respond(HTTPStatus.OK, "ok\n")
        return None

    async def start(self, host: str = "127.0.0.1", port: int = 8765) -> Server:
        """Start listening (port 0: any free port; `server.sockets[0].getsockname()` says which)."""
        return await serve(
            self._connection,
            host,
            port,
            max_size=2 * self.max_message_bytes,
            process_request=self._health,
            server_header=None,  # no "Server: Python/x websockets/y": versions are no one's business
            compression=None,  # arrays do not compress, and deflate would cost every act its latency
        )

    async def close(self) -> None:
        """Stop batching (the websockets server is closed by its owner)."""
        await self.batcher.close()


def refusal_pause_s(refused_in_a_row: int) -> float:
    """How long a connection is not read after `refused_in_a_row` >= 1 refused requests in a row (seconds)."""
    return min(MAX_REFUSAL_PAUSE_S, REFUSAL_PAUSE_S * 2 ** min(refused_in_a_row - 1, 30))


def _token_bytes(token: str) -> bytes:
    if not isinstance(token, str):
        raise InvalidInputError(f"the server's token must be text, got {type(token).__name__}")
    try:
        return token.encode("utf-8")
    except UnicodeEncodeError:  # e.g. an environment variable of bytes that are not UTF-8
        raise InvalidInputError("the server's token (MOSVLA_SERVE_TOKEN) must be valid UTF-8 text") from None


class ServerThread:
    """A PolicyServer listening on its own event loop in a daemon thread (tests, benchmarks, the example, and
    a notebook that serves while it drives robots). `url` is where it listens; `stop()` closes it."""

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        """Start `server` on host:port (0: any free port) and wait until it listens."""
        self.server = server
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="mosvla-policy-server", daemon=True)
        self._thread.start()
        self._listening = asyncio.run_coroutine_threadsafe(server.start(host, port), self.loop).result()
        bound_host, bound_port = self._listening.sockets[0].getsockname()[:2]
        self.url = f"ws://{bound_host}:{bound_port}"

    def stop(self) -> None:
        """Close every connection, stop the batcher and the loop, and join the thread."""

        async def shutdown() -> None:
            self._listening.close()
            await self._listening.wait_closed()
            await self.server.close()

        asyncio.run_coroutine_threadsafe(shutdown(), self.loop).result(timeout=30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=30)
        self.loop.close()
