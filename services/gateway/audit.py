"""The audit trail to the datastore: a sink that never blocks the control loop.

:class:`DatastoreAudit` queues entries and a background thread sends them in batches
(``POST /audit``, idempotent per entry id), retrying with a capped backoff while the datastore
is unreachable. The queue is bounded; entries that overflow it are counted as ``dropped`` and
logged (the in-memory trail of ``GET /gateway/audit`` still has them). The queue and its
sender are :class:`shared.batch_queue.BatchQueue`, as the services' request audit trail's.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable

from services.gateway.runtime import AuditEntry
from shared.batch_queue import BatchQueue
from shared.clients.datastore import DatastoreClient
from shared.schemas.audit import MAX_AUDIT_BATCH, AuditRecord
from shared.tls import ClientTls
from shared.tokens import TokenSource


def to_record(entry: AuditEntry, gateway: str, entry_id: str | None = None) -> AuditRecord:
    return AuditRecord(entry_id=entry_id or uuid.uuid4().hex, gateway=gateway,
                       time_utc=entry.time_utc, device=entry.device, point=entry.point,
                       action=entry.action, requested=entry.requested, written=entry.written,
                       readback=entry.readback, confirmed=entry.confirmed, clamped=entry.clamped,
                       rate_limited=entry.rate_limited, reason=entry.reason[:512],
                       error=None if entry.error is None else entry.error[:2048])


class DatastoreAudit:
    """The gateway's records into a :class:`~shared.batch_queue.BatchQueue` whose sender
    posts them to the datastore (see the module docs)."""

    def __init__(self, datastore_url: str | None, token: str | TokenSource | None, gateway: str,
                 *,
                 client_factory: Callable[[], DatastoreClient] | None = None,
                 max_queue: int = 100_000, flush_s: float = 0.5,
                 max_backoff_s: float = 30.0, tls: ClientTls | None = None) -> None:
        self.gateway = gateway
        self._factory = client_factory or (lambda: DatastoreClient(datastore_url, token=token,
                                                                   timeout_s=10.0, tls=tls))
        self._client: DatastoreClient | None = None
        self._queue: BatchQueue[AuditRecord] = BatchQueue(
            f"gateway {gateway}: audit", self._send, key=_entry_id,
            target=datastore_url or "the datastore", max_queue=max_queue,
            max_batch=MAX_AUDIT_BATCH, flush_s=flush_s, max_backoff_s=max_backoff_s)

    def _send(self, batch: list[AuditRecord]) -> None:
        if self._client is None:        # made in the sender thread, on first use
            self._client = self._factory()
        self._client.write_audit(batch)

    def record(self, entry: AuditEntry) -> None:
        self._queue.record(to_record(entry, self.gateway))

    def pending(self) -> int:
        return self._queue.pending()

    @property
    def sent(self) -> int:
        return self._queue.sent

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    @property
    def failures(self) -> int:
        return self._queue.failures

    @property
    def last_error(self) -> str | None:
        return self._queue.last_error

    def start(self) -> None:
        self._queue.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Send what is queued (one more try, for up to ``timeout_s``), then stop."""
        self._queue.close(timeout_s)
        if self._client is not None:
            self._client.close()


def _entry_id(rec: AuditRecord) -> str:
    return rec.entry_id
