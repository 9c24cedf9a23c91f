"""One build at a time per output root: an exclusive ``flock`` on ``<out_root>/.databuild.lock``.

The kernel drops the lock when its holder exits, however it exits (``kill -9`` included), so a
crashed build never leaves a stale lock behind; the file itself stays and records who held it
last. A second build on the same root refuses at once with the holder named (or waits up to
``wait_s`` seconds), so two builds never interleave their writes.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType

LOCK_NAME = ".databuild.lock"


class BuildLockedError(RuntimeError):
    """Another build holds the output root's lock."""


class BuildLock:
    """``with BuildLock(out_root): ...`` holds the root's lock for the block (re-entrant in one process)."""

    _held: dict[Path, int] = {}  # lock path -> depth, this process

    def __init__(self, out_root: Path, *, wait_s: float = 0.0, poll_s: float = 0.5) -> None:
        self.path = Path(out_root) / LOCK_NAME
        self.wait_s = wait_s
        self.poll_s = poll_s
        self._fd: int | None = None

    def _holder(self) -> str:
        try:
            info = json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return "another process"
        return f"pid {info.get('pid')} on {info.get('host')} since {info.get('since')} ({info.get('command')})"

    def __enter__(self) -> BuildLock:
        key = self.path.resolve()
        if key in self._held:
            self._held[key] += 1
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + self.wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = self._holder()
                    os.close(fd)
                    raise BuildLockedError(
                        f"output root {self.path.parent} is in use by another build: {holder} holds {self.path}; "
                        "wait for it to finish (the lock is released when it exits, even if killed), "
                        "or build into another --out"
                    ) from None
                time.sleep(self.poll_s)
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": datetime.now(UTC).isoformat(timespec="seconds"),
            "command": " ".join(sys.argv[:3]) or "python",
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd
        self._held[key] = 1
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        key = self.path.resolve()
        self._held[key] -= 1
        if self._held[key] > 0:
            return
        del self._held[key]
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
