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
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from shared.auth import declared_scope
from shared.batch_queue import BatchQueue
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


class AuditTrail(BatchQueue[RequestAuditRecord]):
    """A service's request audit trail: queue + sender thread (see the module doc);
    ``deliver`` None: memory only."""

    def __init__(self, service: str, deliver: Deliver | None, *, target: str,
                 max_queue: int = 10_000, flush_s: float = 0.5,
                 max_backoff_s: float = 30.0) -> None:
        super().__init__(f"{service}: request audit", deliver, key=_record_id, target=target,
                         max_queue=max_queue, max_batch=MAX_REQUEST_AUDIT_BATCH,
                         flush_s=flush_s, max_backoff_s=max_backoff_s)
        self.service = service


def _record_id(rec: RequestAuditRecord) -> str:
    return rec.record_id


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

