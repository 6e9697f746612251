"""Concurrent `act` requests batched into one forward, each row with its own skill, run in a worker thread while
the event loop goes on taking requests.

A batch waits, at most `max_wait_s` after its first request and for at most `max_batch` rows, for the robots whose
next request is due within that window: a robot that asked within the last `active_s` is due at its last request
plus its period (a running mean of the time between its requests; one without a period yet is taken as due). So
one robot alone never waits, robots in step share one forward, and a robot out of phase with the others (its
control loop ticks in between) neither waits for them nor makes them wait for it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)
ActFunction = Callable[[np.ndarray, list[str], list[Any]], np.ndarray]  # (B,H,W,3), B texts, B skills -> (B, d_a)


PERIOD_SMOOTHING = 0.3  # weight of the newest interval in a robot's running mean period


@dataclasses.dataclass
class _Pending:
    image: np.ndarray
    instruction: str
    skill: Any
    client: Any
    future: asyncio.Future


@dataclasses.dataclass
class _Arrivals:
    """When a client last asked, and the running mean of the time between its requests (None: one request)."""

    last: float
    period: float | None = None


@dataclasses.dataclass
class BatchStats:
    """What the batcher has run: forwards, rows, and the size of the largest batch."""

    batches: int = 0
    rows: int = 0
    largest: int = 0


class ActBatcher:
    """Collects act requests into batches of up to `max_batch` rows, waiting at most `max_wait_s` after the
    first; with `batching` off every request is a batch of one. `act` is called in one worker thread."""

    def __init__(
        self,
        act: ActFunction,
        max_batch: int = 32,
        max_wait_s: float = 0.005,
        batching: bool = True,
        active_s: float = 1.0,
    ):
        self._act, self.max_batch, self.max_wait_s = act, (max_batch if batching else 1), max_wait_s
        self.active_s = active_s
        self._queue: asyncio.Queue[_Pending] | None = None
        self._runner: asyncio.Task | None = None
        self._arrivals: dict[Any, _Arrivals] = {}
        self.stats = BatchStats()

    def due_clients(self, deadline: float) -> set[Any]:
        """The clients whose next request is due by `deadline` (perf_counter seconds): every client that asked
        within the last `active_s` and either has no period yet or whose last request plus period <= deadline."""
        now = time.perf_counter()
        self._arrivals = {c: a for c, a in self._arrivals.items() if now - a.last <= self.active_s}
        return {c for c, a in self._arrivals.items() if a.period is None or a.last + a.period <= deadline}

    def forget(self, client: Any) -> None:
        """`client` left (its connection closed): batches stop waiting for it."""
        self._arrivals.pop(client, None)

    def _arrived(self, client: Any) -> None:
        now = time.perf_counter()
        seen = self._arrivals.get(client)
        if seen is None or now - seen.last > self.active_s:  # new, or back after a pause: no period to go by
            self._arrivals[client] = _Arrivals(now)
            return
        interval = now - seen.last
        period = interval if seen.period is None else (1 - PERIOD_SMOOTHING) * seen.period + PERIOD_SMOOTHING * interval
        self._arrivals[client] = _Arrivals(now, period)

    async def act(self, image: np.ndarray, instruction: str, skill: Any, client: Any = None) -> np.ndarray:
        """The action (d_a,) for one image (H, W, 3) uint8, instruction and skill, computed in some batch;
        `client` says which robot asks (batches wait for the robots that are due)."""
        self._arrived(client)
        if self._queue is None:
            self._queue = asyncio.Queue()
            self._runner = asyncio.create_task(self._run())
        future = asyncio.get_running_loop().create_future()
        await self._queue.put(_Pending(image, instruction, skill, client, future))
        return await future

    async def close(self) -> None:
        """Stop the batching task (pending requests are cancelled)."""
        if self._runner is not None:
            self._runner.cancel()
            await asyncio.gather(self._runner, return_exceptions=True)

    async def _run(self) -> None:
        assert self._queue is not None
        while True:
            batch = [await self._queue.get()]
            deadline = time.perf_counter() + self.max_wait_s
            awaited = self.due_clients(deadline) - {batch[0].client} if self.max_batch > 1 else set()
            while len(batch) < self.max_batch and (awaited or not self._queue.empty()):
                if not self._queue.empty():  # whatever has arrived joins, due or not
                    pending = self._queue.get_nowait()
                else:
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    try:
                        pending = await asyncio.wait_for(self._queue.get(), remaining)
                    except TimeoutError:
                        break
                batch.append(pending)
                awaited.discard(pending.client)
            live = [p for p in batch if not p.future.done()]  # a vanished client's request is dropped
            for group in _by_image_shape(live):
                await self._forward(group)

    async def _forward(self, group: list[_Pending]) -> None:
        """One forward of `group`; never raises. An error reaches only this group's requests: a group of one gets
        it; a larger one acts on each row alone (one bad row must not fail the others), but where the error
        holds the batch's actions and names its bad rows (the policy's NonFiniteActionError: `rows`, `actions`)
        the other rows get their actions at once and only the bad rows are run again, alone."""
        loop = asyncio.get_running_loop()
        try:
            images = np.stack([p.image for p in group])
            actions = await loop.run_in_executor(
                None, self._act, images, [p.instruction for p in group], [p.skill for p in group]
            )
            actions = np.asarray(actions, np.float32)
            if actions.ndim != 2 or len(actions) != len(group):
                raise RuntimeError(f"act returned actions of shape {actions.shape} for {len(group)} requests")
        except Exception as error:
            if len(group) == 1:
                _settle(group[0], error=error)
                return
            good = _good_rows(error, len(group))
            if good:
                self._count(group, len(good))
            for row, pending in enumerate(group):
                if row in good:
                    _settle(pending, result=good[row])
                else:
                    await self._forward([pending])
            return
        self._count(group, len(group))
        for pending, action in zip(group, actions, strict=True):
            _settle(pending, result=action)

    def _count(self, group: list[_Pending], served: int) -> None:
        self.stats.batches += 1
        self.stats.rows += served
        self.stats.largest = max(self.stats.largest, len(group))


def _good_rows(error: Exception, rows: int) -> dict[int, np.ndarray]:
    """{row: its action} for the rows of a failed batch of `rows` whose finite actions `error` holds and does not
    name as bad: an error with `rows` and `actions` (rows, d_a), as NonFiniteActionError; none for any other."""
    bad, actions = getattr(error, "rows", None), getattr(error, "actions", None)
    if not isinstance(bad, list | tuple) or not all(isinstance(b, int) for b in bad):
        return {}
    if not isinstance(actions, np.ndarray) or actions.ndim != 2 or len(actions) != rows:
        return {}
    return {
        row: actions[row].astype(np.float32)
        for row in range(rows)
        if row not in bad and bool(np.isfinite(actions[row]).all())
    }


def _by_image_shape(batch: list[_Pending]) -> list[list[_Pending]]:
    groups: dict[tuple, list[_Pending]] = {}
    for pending in batch:
        groups.setdefault(pending.image.shape, []).append(pending)
    return list(groups.values())


def _settle(pending: _Pending, result: Any = None, error: BaseException | None = None) -> None:
    if pending.future.done():  # the client went away meanwhile
        return
    if error is not None:
        pending.future.set_exception(error)
    else:
        pending.future.set_result(result)
