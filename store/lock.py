"""Per-artifact locks: an flock'ed file holding who has it (pid, host, run, since).

flock locks belong to an open file description, so two threads of one process that each open
the lock file exclude each other too (sweep points sharing an upstream stage rely on this).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path


class LockTimeout(RuntimeError):
    """The artifact stayed locked by another run for longer than the timeout."""


def _describe(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "another run"
    since = info.get("since")
    when = time.strftime("%H:%M:%S", time.localtime(since)) if since else "?"
    return f"run {info.get('run', '?')} (pid {info.get('pid', '?')} on {info.get('host', '?')}, since {when})"


def _flock(path: Path, mode: int, timeout: float | None, blocked, timeout_message) -> int:
    """Open `path` (made if missing) and flock it in `mode` (LOCK_EX or LOCK_SH), polling
    every 50 ms while another holds it: `blocked()` is called once when it is held, and after
    `timeout` s (None: forever) the file is closed and LockTimeout(timeout_message()) raised.
    Returns the locked file descriptor."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = None if timeout is None else time.monotonic() + timeout
    waited = False
    while True:
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
            return fd
        except BlockingIOError:
            if not waited:
                waited = True
                blocked()
            if deadline is not None and time.monotonic() > deadline:
                os.close(fd)
                raise LockTimeout(timeout_message()) from None
            time.sleep(0.05)


class ArtifactLock:
    """Exclusive lock on one artifact. Use as a context manager.

    If another run holds it, `on_wait(message)` is called once and the lock is waited for, up to
    `timeout` seconds (None: forever), after which LockTimeout says who holds it.
    """

    lost = False        # an flock is held until released (a remote lease can be lost)

    def __init__(self, path: Path, run_id: str, *, timeout: float | None = None, on_wait=None):
        self.path = path
        self.run_id = run_id
        self.timeout = timeout
        self.on_wait = on_wait
        self._fd: int | None = None

    def acquire(self) -> "ArtifactLock":
        holder = []             # who holds it, read once when it turns out to be held

        def blocked():
            holder.append(_describe(self.path))
            if self.on_wait is not None:
                self.on_wait(f"waiting for {self.path.stem}: locked by {holder[0]}")

        fd = _flock(self.path, fcntl.LOCK_EX, self.timeout, blocked,
                    lambda: f"{self.path.stem} is locked by {holder[0]}; wait for it to finish "
                            "or stop that run")
        info = {"pid": os.getpid(), "host": socket.gethostname(), "run": self.run_id,
                "since": time.time()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> "ArtifactLock":
        return self if self._fd is not None else self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def is_locked(path: Path) -> bool:
    """True when some process holds the lock at `path` right now."""
    if not path.exists():
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


class StoreLock:
    """A whole-store flock at `path`: exclusive for gc, shared for a run while it registers
    (writes its manifest), so that gc never decides what to keep from manifests that are
    about to change. `timeout` seconds (None: forever) before LockTimeout; `on_wait` is
    called once if the lock is not free at once."""

    def __init__(self, path: Path, *, exclusive: bool, timeout: float | None = None,
                 on_wait=None, what: str = "the store"):
        self.path, self.exclusive, self.timeout = path, exclusive, timeout
        self.on_wait, self.what = on_wait, what
        self._fd: int | None = None

    def __enter__(self) -> "StoreLock":
        def blocked():
            if self.on_wait is not None:
                self.on_wait(f"waiting for {self.what}")

        self._fd = _flock(self.path, fcntl.LOCK_EX if self.exclusive else fcntl.LOCK_SH,
                          self.timeout, blocked,
                          lambda: f"{self.what} stayed busy for {self.timeout:.0f} s; try "
                                  "again when it is done")
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None
