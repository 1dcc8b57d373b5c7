"""Every state-changing request of a service, recorded (issue 28 item 6).

:class:`AuditMiddleware` (outside :class:`shared.service.GuardMiddleware`, so it sees the
guard's refusals too) makes one :class:`~shared.schemas.request_audit.RequestAuditRecord` per
POST/PUT/PATCH/DELETE: the time it arrived, the service, the principal the guard set
(``anonymous`` without a token, ``unknown`` for a token refused as unknown, expired or
revoked), the scope the operation declares in the OpenAPI document, the method, the route
*template* and the path parameters, the final status and a request id (sent back as
``X-Request-Id``). Never a body, a query string, a header or a token. Operations marked
``COMPUTES`` in the document (``x-ems-computes``: the POSTs predict, solve, training data,
residual oracle) change nothing and are not recorded, nor is a successful append of the trail itself (``POST /audit/requests``: it would
record its own delivery).

:class:`AuditTrail` queues the records (bounded: when full the oldest is dropped and counted,
one log line per minute at most) and a background thread delivers them in batches — over
HTTP to the datastore (``POST /audit/requests`` with the service's own token, scope
``audit``), or, in the datastore, straight into its database — retrying with a capped backoff
while the target is down. A record keeps its id across retries, so a batch the datastore
stored but whose answer was lost stores nothing twice. Without a datastore URL (a unit test)
the records stay in memory (:meth:`AuditTrail.recent`, the latest 10,000; older ones are
counted as dropped without a log line) and the service says so once.
``/ready`` shows the trail's figures in ``detail.audit``.
"""

from __future__ import annotations

import logging
import re
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from shared.auth import declared_scope
from shared.errors import EmsError
from shared.schemas.request_audit import (
    AUDITED_METHODS,
    MAX_REQUEST_AUDIT_BATCH,
    RequestAuditRecord,
)
from shared.settings import ClientUrls, ServiceSettings
from shared.tls import ClientTls
from shared.tokens import TokenSource

log = logging.getLogger("resems.audit_trail")

Deliver = Callable[[list[RequestAuditRecord]], None]
"""Stores a batch or raises (EmsError, OSError): the trail retries it."""
TRAIL_ROUTE = "/audit/requests"
DROP_LOG_INTERVAL_S = 60.0
REQUEST_ID_HEADER = b"x-request-id"
COMPUTES_EXTENSION = "x-ems-computes"
"""The OpenAPI extension of an operation that changes nothing (``shared.service.COMPUTES``)."""


AUDIT_RESOURCE_STATE = "audit_resource_ids"


def name_resource(request: Any, **ids: str) -> None:
    """A route that creates a resource named in its body or answer (``POST /runs``, ``POST
    /simulations``) names it for the audit record, beside the path's ids: the record keeps
    the id, never the body."""
    current = getattr(request.state, AUDIT_RESOURCE_STATE, None) or {}
    setattr(request.state, AUDIT_RESOURCE_STATE, {**current, **ids})


class AuditTrail:
    """Queue + sender thread (see the module doc). ``deliver`` None: memory only."""

    def __init__(self, service: str, deliver: Deliver | None, *, target: str,
                 max_queue: int = 10_000, flush_s: float = 0.5,
                 max_backoff_s: float = 30.0) -> None:
        self.service = service
        self.target = target
        self._deliver = deliver
        self._queue: deque[RequestAuditRecord] = deque()
        self.max_queue = max_queue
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
            log.info("%s: request audit records are kept in memory only (%s)", service, target)

    @property
    def delivers(self) -> bool:
        return self._deliver is not None

    def record(self, rec: RequestAuditRecord) -> None:
        with self._cv:
            if len(self._queue) >= self.max_queue:
                self._queue.popleft()
                self.dropped += 1
                if self._deliver is not None:   # memory only: a ring buffer, by design
                    self._log_drops()
            self._queue.append(rec)
            if self._deliver is not None and self._thread is None and not self._stop:
                self._thread = threading.Thread(target=self._run, daemon=True,
                                                name=f"audit-trail-{self.service}")
                self._thread.start()
            self._cv.notify()

    def _log_drops(self) -> None:
        now_s = time.monotonic()
        if now_s - self._last_drop_log_s < DROP_LOG_INTERVAL_S:
            return
        new, self._dropped_logged = self.dropped - self._dropped_logged, self.dropped
        self._last_drop_log_s = now_s
        log.error("%s: request audit queue full: %d record(s) dropped since the last report, "
                  "%d in all (%s: %s)", self.service, new, self.dropped, self.target,
                  self.last_error)

    def pending(self) -> int:
        with self._cv:
            return len(self._queue)

    def recent(self) -> list[RequestAuditRecord]:
        """What is queued: in memory-only mode, every record kept (oldest first)."""
        with self._cv:
            return list(self._queue)

    def status(self) -> str:
        """One line for ``/ready``'s detail."""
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
        """Deliver what is queued (for up to ``timeout_s``), then stop."""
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
                                                           MAX_REQUEST_AUDIT_BATCH))]
            if not batch:
                continue
            try:
                self._deliver(batch)
            except (EmsError, OSError) as exc:
                with self._cv:
                    self.failures += 1
                    self.last_error = str(exc)[:200]
                    if self._stop:
                        log.error("%s: %d request audit record(s) not delivered at shutdown: "
                                  "%s", self.service, len(self._queue), self.last_error)
                        return
                    self._cv.wait(backoff)
                backoff = min(backoff * 2, self.max_backoff_s)
                continue
            except Exception:       # a bug must not kill the sender: log, back off, retry
                log.exception("%s: delivering request audit records failed", self.service)
                with self._cv:
                    self.failures += 1
                    self._cv.wait(backoff)
                backoff = min(backoff * 2, self.max_backoff_s)
                continue
            backoff = self.flush_s
            with self._cv:
                ids = {r.record_id for r in batch}
                # the head is the batch unless overflow dropped some of it meanwhile
                while self._queue and self._queue[0].record_id in ids:
                    self._queue.popleft()
                self.sent += len(batch)
                self._cv.notify_all()


def configured_datastore_url(settings: ServiceSettings) -> str | None:
    """The datastore URL a service was *given* (its settings or ``EMS_DATASTORE_URL``); None
    when it only has the default (a unit test): then its trail stays in memory."""
    if not getattr(settings, "gateway_audit_to_datastore", True):
        return None
    if "datastore_url" in settings.model_fields_set:
        return str(settings.datastore_url)  # type: ignore[attr-defined]
    urls = ClientUrls()
    return urls.datastore_url if "datastore_url" in urls.model_fields_set else None


def http_delivery(url: str, token: TokenSource, tls: ClientTls, timeout_s: float) -> Deliver:
    """Batches to the datastore's ``POST /audit/requests`` (one client, made on first use)."""
    from shared.clients.datastore import DatastoreClient

    client: list[DatastoreClient] = []

    def deliver(records: list[RequestAuditRecord]) -> None:
        if not client:
            client.append(DatastoreClient(url, token=token, timeout_s=timeout_s, tls=tls))
        client[0].write_request_audit(records)

    return deliver


def trail_for(service: str, settings: ServiceSettings, deliver: Deliver | None = None
              ) -> AuditTrail:
    """The trail of ``service``: ``deliver`` (the datastore's own), else the configured
    datastore over HTTP, else memory only."""
    if deliver is not None:
        return AuditTrail(service, deliver, target="the database")
    url = configured_datastore_url(settings)
    if url is None:
        return AuditTrail(service, None, target="no EMS_DATASTORE_URL")
    return AuditTrail(service, http_delivery(url, settings.client_token(),
                                             settings.client_tls(), 10.0), target=url)


class AuditMiddleware:
    """Pure ASGI middleware: one audit record per state-changing request (module doc)."""

    def __init__(self, app: ASGIApp, *, trail: AuditTrail, service: str) -> None:
        self.app = app
        self.trail = trail
        self.service = service
        self._ops: list[tuple[re.Pattern[str], str, dict[str, tuple[str | None, bool]]]] | None = None

    def _operations(self, app: Any) -> list[tuple[re.Pattern[str], str, dict[str, tuple[str | None, bool]]]]:
        """(path regex, route template, {method: declared scope}) of the app's OpenAPI
        document, literal routes before parametrized ones (``/models/{name}/aliases`` is
        not ``/models/{name}/versions/{version}``)."""
        if self._ops is None:
            doc = app.openapi()
            ops = []
            for path, item in doc.get("paths", {}).items():
                pattern = re.sub(r"\\\{([A-Za-z_][A-Za-z0-9_]*)\\\}", r"(?P<\1>[^/]+)",
                                 re.escape(path))
                ops.append((re.compile(f"^{pattern}$"), path,
                            {m.upper(): (declared_scope(op), bool(op.get(COMPUTES_EXTENSION)))
                             for m, op in item.items() if isinstance(op, dict)}))
            self._ops = sorted(ops, key=lambda o: (o[1].count("{"), o[1]))
        return self._ops

    def _route_of(self, app: Any, scope: Scope
                  ) -> tuple[str | None, dict[str, Any], tuple[str | None, bool]]:
        """The route template, its path parameters, the scope it declares and whether it only
        computes. The router
        put the route it chose in the scope; a request the guard refused never reached it,
        so its path is matched against the OpenAPI document's templates."""
        method = scope["method"]
        chosen = scope.get("route")
        template = getattr(chosen, "path", None)
        params = dict(scope.get("path_params") or {})
        unknown: tuple[str | None, bool] = (None, False)
        if app is None:
            return template, params, unknown
        for regex, path, methods in self._operations(app):
            if template is not None:
                if path == template:
                    return template, params, methods.get(method, unknown)
                continue
            m = regex.match(scope.get("path", ""))
            if m is not None and method in methods:
                return path, m.groupdict(), methods[method]
        return template, params, unknown

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in AUDITED_METHODS:
            await self.app(scope, receive, send)
            return
        arrived = datetime.now(UTC)
        request_id = uuid.uuid4().hex
        state = scope.setdefault("state", {})
        status = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                message = {**message, "headers": [*message.get("headers", []),
                                                  (REQUEST_ID_HEADER, request_id.encode())]}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            try:
                self._record(scope, state, arrived, request_id, status)
            except Exception:           # the audit never breaks the answer
                log.exception("%s: cannot make a request audit record", self.service)

    def _record(self, scope: Scope, state: dict[str, Any], arrived: datetime,
                request_id: str, status: int) -> None:
        method = scope["method"]
        route, params, (needed, computes) = self._route_of(scope.get("app"), scope)
        if computes or (route == TRAIL_ROUTE and status < 400):
            return
        params = {**params, **(state.get(AUDIT_RESOURCE_STATE) or {})}
        principal = state.get("principal")
        if principal is not None:
            name = principal.name
        else:
            name = "unknown" if state.get("auth_refused", "missing") != "missing" \
                else "anonymous"
        self.trail.record(RequestAuditRecord(
            record_id=uuid.uuid4().hex, request_id=request_id, time_utc=arrived,
            service=self.service, principal=name[:64], scope=needed, method=method,
            route=route, resource_ids={k: str(v)[:256] for k, v in list(params.items())[:8]},
            status=status))

