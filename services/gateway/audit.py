"""The audit trail to the datastore: a sink that never blocks the control loop.

:class:`DatastoreAudit` queues entries and a background thread sends them in batches
(``POST /audit``, idempotent per entry id), retrying with a capped backoff while the datastore
is unreachable. The queue is bounded; entries that overflow it are counted as ``dropped`` and
logged (the in-memory trail of ``GET /gateway/audit`` still has them).
"""

from __future__ import annotations

import logging
import threading
import uuid
from collections import deque
from collections.abc import Callable

from services.gateway.runtime import AuditEntry
from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError
from shared.schemas.audit import MAX_AUDIT_BATCH, AuditRecord
from shared.tokens import TokenSource

log = logging.getLogger("resems.gateway.audit")


def to_record(entry: AuditEntry, gateway: str, entry_id: str | None = None) -> AuditRecord:
    return AuditRecord(entry_id=entry_id or uuid.uuid4().hex, gateway=gateway,
                       time_utc=entry.time_utc, device=entry.device, point=entry.point,
                       action=entry.action, requested=entry.requested, written=entry.written,
                       readback=entry.readback, confirmed=entry.confirmed, clamped=entry.clamped,
                       rate_limited=entry.rate_limited, reason=entry.reason[:512],
                       error=None if entry.error is None else entry.error[:2048])


class DatastoreAudit:
    """Queue + sender thread (see the module docs)."""

    def __init__(self, datastore_url: str | None, token: str | TokenSource | None,
                 gateway: str, *,
                 client_factory: Callable[[], DatastoreClient] | None = None,
                 max_queue: int = 100_000, flush_s: float = 0.5,
                 max_backoff_s: float = 30.0) -> None:
        self.gateway = gateway
        self._factory = client_factory or (lambda: DatastoreClient(datastore_url, token=token,
                                                                   timeout_s=10.0))
        self._queue: deque[AuditRecord] = deque()
        self._max_queue = max_queue
        self._flush_s = flush_s
        self._max_backoff_s = max_backoff_s
        self._cv = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.dropped = 0
        self.failures = 0
        self.last_error: str | None = None

    def record(self, entry: AuditEntry) -> None:
        rec = to_record(entry, self.gateway)
        with self._cv:
            if len(self._queue) >= self._max_queue:
                self._queue.popleft()
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 1000 == 0:
                    log.error("audit queue full: %d entries dropped (datastore: %s)",
                              self.dropped, self.last_error)
            self._queue.append(rec)
            self._cv.notify()

    def pending(self) -> int:
        with self._cv:
            return len(self._queue)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="gateway-audit", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Send what is queued (for up to ``timeout_s``), then stop."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        client = self._factory()
        backoff = self._flush_s
        try:
            while True:
                with self._cv:
                    if not self._queue and not self._stop:
                        self._cv.wait(self._flush_s)
                    if not self._queue and self._stop:
                        return
                    batch = [self._queue[i] for i in range(min(len(self._queue),
                                                               MAX_AUDIT_BATCH))]
                if not batch:
                    continue
                try:
                    client.write_audit(batch)
                except (EmsError, OSError) as exc:
                    self.failures += 1
                    self.last_error = str(exc)
                    if self._stop:
                        log.error("audit: %d entries not sent at shutdown: %s",
                                  self.pending(), exc)
                        return
                    with self._cv:
                        self._cv.wait(backoff)
                    backoff = min(backoff * 2, self._max_backoff_s)
                    continue
                backoff = self._flush_s
                with self._cv:
                    for _ in batch:     # only this thread pops, so the head is the batch
                        self._queue.popleft()
                    self.sent += len(batch)
        finally:
            client.close()
