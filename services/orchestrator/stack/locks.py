"""Who holds a stack's supervisor and keeper role: an ``flock`` each (issue 26).

A supervisor holds ``<state>.supervisor.lock`` for as long as it lives, a keeper
``<state>.keeper.lock``. The kernel drops a lock the moment its holder dies, however it dies
(``kill -9`` included, before anyone reaps it), so "is the lock held?" answers "is the role
taken?" without trusting a pid that may since belong to another program, and two processes
never both take one role: the keeper and an ``ems up`` that both see a dead supervisor both
start one, the first to get the lock supervises and the other exits.

The files stay (an unlinked lock file races with the next holder); their content is nothing.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path

LOCK_RETRY_S = 0.05
"""Interval between attempts while waiting for a lock [s]."""


def role_lock_path(state_file: Path, role: str) -> Path:
    """``var/ems-up.supervisor.lock`` for ``var/ems-up.json`` and role ``supervisor``."""
    return state_file.with_name(f"{state_file.stem}.{role}.lock")


class RoleLock:
    """An exclusive ``flock`` on one role's lock file, held until :meth:`release` or death."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    def acquire(self, wait_s: float) -> bool:
        """Take the lock, waiting up to ``wait_s`` [s]; False when another holds it.

        Waiting, not one try: a probe (:meth:`held`) takes the lock for an instant.
        """
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                self._fd = fd
                return True
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    os.close(fd)
                    return False
                time.sleep(LOCK_RETRY_S)

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def held(self) -> bool:
        """Whether some process holds the role now (this one included)."""
        if self._fd is not None:
            return True
        return held(self.path)


def held(path: Path) -> bool:
    """Whether some process holds the lock at ``path`` now (a non-blocking probe)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CLOEXEC)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)
