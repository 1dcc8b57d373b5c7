"""A bounded queue whose records a background thread delivers in batches, retrying.

What an audit trail needs and must not cost the request or control loop that makes the
records: :meth:`BatchQueue.record` never blocks on the target. A sender thread (started with
the first record, or by :meth:`BatchQueue.start`) hands batches to ``deliver``; when it
raises (:class:`~shared.errors.EmsError`, :class:`OSError`: the target is down) the batch
stays queued and is tried again after a backoff doubling from ``flush_s`` to
``max_backoff_s``. Records keep their identity (``key``) across retries, so a target that
skips what it stored (``POST /audit`` and ``POST /audit/requests`` are idempotent per record
id) stores a retried batch once. When the queue is full the oldest record is dropped and
counted, with one log line per minute at most. Without ``deliver`` the queue is a ring
buffer in memory (:meth:`BatchQueue.recent`). Used by the services' request audit trail
(``shared/audit_trail.py``) and the gateway's set-point audit (``services/gateway/audit.py``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

from shared.errors import EmsError

log = logging.getLogger("resems.batch_queue")

T = TypeVar("T")
DROP_LOG_INTERVAL_S = 60.0
"""At most one log line per this interval [s] about records dropped from a full queue."""


class BatchQueue(Generic[T]):
    """Queue + sender thread (see the module doc). ``name`` starts every log line."""

    def __init__(self, name: str, deliver: Callable[[list[T]], None] | None, *,
                 key: Callable[[T], str], target: str, max_queue: int = 10_000,
                 max_batch: int = 1000, flush_s: float = 0.5,
                 max_backoff_s: float = 30.0) -> None:
        self.name = name
        self.target = target
        self._deliver = deliver
        self._key = key
        self._queue: deque[T] = deque()
        self.max_queue = max_queue
        self.max_batch = max_batch
        self.flush_s = flush_s
        self.max_backoff_s = max_backoff_s
        self._cv = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.dropped = 0
        self.failures = 0
        self.last_error: str | None = None
        self._dropped_logged = 0
        self._last_drop_log_s = -DROP_LOG_INTERVAL_S
        if deliver is None:
            log.info("%s records are kept in memory only (%s)", name, target)

    @property
    def delivers(self) -> bool:
        return self._deliver is not None

    def start(self) -> None:
        """Start the sender now (else the first record does)."""
        with self._cv:
            self._start_locked()

    def _start_locked(self) -> None:
        if self._deliver is not None and self._thread is None and not self._stop:
            self._thread = threading.Thread(target=self._run, daemon=True, name=self.name)
            self._thread.start()

    def record(self, item: T) -> None:
        with self._cv:
            if len(self._queue) >= self.max_queue:
                self._queue.popleft()
                self.dropped += 1
                if self._deliver is not None:   # memory only: a ring buffer, by design
                    self._log_drops()
            self._queue.append(item)
            self._start_locked()
            self._cv.notify()

    def _log_drops(self) -> None:
        now_s = time.monotonic()
        if now_s - self._last_drop_log_s < DROP_LOG_INTERVAL_S:
            return
        new, self._dropped_logged = self.dropped - self._dropped_logged, self.dropped
        self._last_drop_log_s = now_s
        log.error("%s queue full: %d record(s) dropped since the last report, %d in all "
                  "(%s: %s)", self.name, new, self.dropped, self.target, self.last_error)

    def pending(self) -> int:
        with self._cv:
            return len(self._queue)

    def recent(self) -> list[T]:
        """What is queued: in memory-only mode, every record kept (oldest first)."""
        with self._cv:
            return list(self._queue)

    def status(self) -> str:
        """One line for a readiness or status answer."""
        where = self.target if self.delivers else f"memory only ({self.target})"
        text = (f"to {where}: {self.sent} sent, {self.pending()} queued, "
                f"{self.dropped} dropped")
        if self.failures:
            text += f", {self.failures} failed deliveries (last: {self.last_error})"
        return text

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Wait until the queue is empty (True) or ``timeout_s`` passed (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            self._cv.notify_all()
            while self._queue and self._deliver is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.05))
        return True

    def close(self, timeout_s: float = 5.0) -> None:
        """Deliver what is queued (one more try, for up to ``timeout_s``), then stop."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
            thread = self._thread
        if thread is not None:
            thread.join(timeout_s)

    def _run(self) -> None:
        assert self._deliver is not None
        backoff = self.flush_s
        while True:
            with self._cv:
                if not self._queue and not self._stop:
                    self._cv.wait(self.flush_s)
                if not self._queue and self._stop:
                    return
                batch = [self._queue[i] for i in range(min(len(self._queue),
                                                           self.max_batch))]
            if not batch:
                continue
            try:
                self._deliver(batch)
            except (EmsError, OSError) as exc:
                with self._cv:
                    self.failures += 1
                    self.last_error = str(exc)[:200]
                    if self._stop:
                        log.error("%s: %d record(s) not delivered at shutdown: %s", self.name,
                                  len(self._queue), self.last_error)
                        return
                    self._cv.wait(backoff)
                backoff = min(backoff * 2, self.max_backoff_s)
                continue
            except Exception:       # a bug must not kill the sender: log, back off, retry
                log.exception("%s: delivering records failed", self.name)
                with self._cv:
                    self.failures += 1
                    if self._stop:
                        return
                    self._cv.wait(backoff)
                backoff = min(backoff * 2, self.max_backoff_s)
                continue
            backoff = self.flush_s
            with self._cv:
                keys = {self._key(r) for r in batch}
                # the head is the batch unless overflow dropped some of it meanwhile
                while self._queue and self._key(self._queue[0]) in keys:
                    self._queue.popleft()
                self.sent += len(batch)
                self._cv.notify_all()
