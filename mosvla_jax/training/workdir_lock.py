"""One training process per workdir (per process id): an exclusive lock held for the whole run.

The lock is an advisory `fcntl.flock` on `<workdir>/.train-lock.<process id>`. The kernel drops it when the
holder exits, however it exits (SIGKILL included), so a lock left by a killed run is simply taken over; the
file keeps the holder's pid, host and start time to name it in the refusal.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import IO

from mosvla_jax.errors import WorkdirLockedError


class WorkdirLock:
    """Holds the lock of (workdir, process_index) from `acquire()` to `release()` (or the process's end).

    `previous_holder` is what the lock file said when this process took it over from a run that had stopped
    (None for a fresh lock).
    """

    def __init__(self, workdir: str | Path, process_index: int = 0):
        self.path = Path(workdir) / f".train-lock.{process_index}"
        self._file: IO[str] | None = None
        self.previous_holder: dict | None = None

    def acquire(self) -> WorkdirLock:
        """Take the lock, or raise WorkdirLockedError naming the live holder. Returns self."""
        handle = open(self.path, "a+")  # noqa: SIM115 - kept open while the lock is held
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(handle)
            handle.close()
            who = (
                f"pid {holder.get('pid')} on {holder.get('host')}, started {holder.get('started')}"
                if holder
                else "another process"
            )
            raise WorkdirLockedError(
                f"{str(self.path.parent)!r} is in use by a training run ({who}); two runs in one workdir would "
                "overwrite each other's checkpoints. Wait for it, stop it, or choose another --config.workdir"
            ) from None
        self.previous_holder = _read_holder(handle)
        handle.seek(0)
        handle.truncate()
        handle.write(
            json.dumps(
                {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
            )
        )
        handle.flush()
        self._file = handle
        return self

    def release(self) -> None:
        """Drop the lock (the file stays, empty, for the next run)."""
        if self._file is None:
            return
        self._file.seek(0)
        self._file.truncate()
        self._file.flush()
        fcntl.flock(self._file, fcntl.LOCK_UN)
        self._file.close()
        self._file = None

    def __enter__(self) -> WorkdirLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_holder(handle: IO[str]) -> dict | None:
    handle.seek(0)
    text = handle.read().strip()
    try:
        return json.loads(text) if text else None
    except json.JSONDecodeError:
        return None
