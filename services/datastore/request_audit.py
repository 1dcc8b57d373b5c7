"""The request audit trail (issue 28 item 6): table ``request_audit`` and its endpoints.

``POST /audit/requests`` appends the records a service's audit trail (``shared/audit_trail.py``)
sends, idempotent per ``record_id`` so that a retried batch stores nothing twice; it needs
the scope ``audit``, which every service's own token holds and which grants nothing else.
``GET /audit/requests`` reads them in time order with filters and a cursor; it needs
``admin``: the trail maps every principal, service and resource and when each was used, which
is what an attacker holding a dashboard's ``read`` token would want first, and answering
"who finished this run" is the administrator's question, not the dashboard's.
The datastore's own requests go into the table directly (:class:`DatabaseDelivery`), not over
HTTP to itself.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime
from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool

from services.datastore.db import Database
from services.datastore.tables import metadata
from shared.auth import Requires, Scope
from shared.errors import EmsError, ErrorCode
from shared.schemas.base import AwareDatetime
from shared.schemas.request_audit import (
    CURSOR_PATTERN,
    NAME_PATTERN,
    OUTCOME_PATTERN,
    Method,
    RequestAuditBatch,
    RequestAuditPage,
    RequestAuditRecord,
    RequestAuditWriteResult,
)

request_audit = sa.Table(
    "request_audit",
    metadata,
    sa.Column("seq", sa.BigInteger().with_variant(sa.Integer, "sqlite"), primary_key=True,
              autoincrement=True),
    sa.Column("record_id", sa.String(32), nullable=False, unique=True),
    sa.Column("request_id", sa.String(32), nullable=False),
    sa.Column("time_utc_us", sa.BigInteger, nullable=False),
    sa.Column("service", sa.String(64), nullable=False),
    sa.Column("principal", sa.String(64), nullable=False),
    sa.Column("scope", sa.String(16), nullable=True),
    sa.Column("method", sa.String(8), nullable=False),
    sa.Column("route", sa.String(256), nullable=True),
    # the path parameters' values joined by "/" (run id; model name/version): what the
    # resource filter matches
    sa.Column("resource", sa.Text, nullable=False),
    sa.Column("resource_ids", sa.JSON, nullable=False),
    sa.Column("status", sa.Integer, nullable=False),
    sa.Index("ix_request_audit_time", "time_utc_us", "seq"),
    sa.Index("ix_request_audit_resource", "resource"),
)

_US = 1_000_000
MAX_PAGE = 10_000


def _us(t: datetime) -> int:
    return round(t.timestamp() * _US)


def resource_text(resource_ids: dict[str, str]) -> str:
    return "/".join(resource_ids.values())


def write_request_audit(db: Database, records: list[RequestAuditRecord]
                        ) -> RequestAuditWriteResult:
    """Store the records not stored yet (by record_id), in one transaction."""
    if not records:
        return RequestAuditWriteResult(written=0, duplicates=0)
    ids = list(dict.fromkeys(r.record_id for r in records))
    t = request_audit
    with db.write() as conn:
        seen = set(conn.execute(sa.select(t.c.record_id).where(t.c.record_id.in_(ids)))
                   .scalars())
        rows = []
        for r in records:
            if r.record_id in seen:
                continue
            seen.add(r.record_id)
            row = r.model_dump(exclude={"time_utc"})
            row["time_utc_us"] = _us(r.time_utc)
            row["resource"] = resource_text(r.resource_ids)
            rows.append(row)
        if rows:
            conn.execute(t.insert(), rows)
    return RequestAuditWriteResult(written=len(rows), duplicates=len(records) - len(rows))


def _outcome(q: sa.Select, outcome: str) -> sa.Select:
    status = request_audit.c.status
    if outcome.endswith("xx"):
        low = int(outcome[0]) * 100
        return q.where(status >= low, status < low + 100)
    return q.where(status == int(outcome))


def read_request_audit(db: Database, *, service: str | None = None,
                       principal: str | None = None, method: str | None = None,
                       route: str | None = None, resource: str | None = None,
                       outcome: str | None = None, start_utc: datetime | None = None,
                       end_utc: datetime | None = None, cursor: str | None = None,
                       limit: int = 1000) -> RequestAuditPage:
    """Records in time order (``start_utc ≤ time_utc < end_utc``: an end before the start is
    an empty range, as in ``GET /audit``), after ``cursor``."""
    t = request_audit
    q = sa.select(t)
    for column, value in ((t.c.service, service), (t.c.principal, principal),
                          (t.c.method, method), (t.c.route, route)):
        if value is not None:
            q = q.where(column == value)
    if resource is not None:
        # a run id matches its records; "model" matches every version of model/<version>
        q = q.where(sa.or_(t.c.resource == resource,
                           t.c.resource.startswith(resource + "/", autoescape=True)))
    if outcome is not None:
        q = _outcome(q, outcome)
    if start_utc is not None:
        q = q.where(t.c.time_utc_us >= _us(start_utc))
    if end_utc is not None:
        q = q.where(t.c.time_utc_us < _us(end_utc))
    if cursor is not None:
        time_us, seq = (int(p) for p in cursor.split("-"))
        q = q.where(sa.or_(t.c.time_utc_us > time_us,
                           sa.and_(t.c.time_utc_us == time_us, t.c.seq > seq)))
    q = q.order_by(t.c.time_utc_us, t.c.seq).limit(limit + 1)
    with db.read() as conn:
        rows = conn.execute(q).mappings().all()
    more = len(rows) > limit
    rows = rows[:limit]
    out = []
    for row in rows:
        d = {k: row[k] for k in RequestAuditRecord.model_fields if k != "time_utc"}
        d["time_utc"] = datetime.fromtimestamp(row["time_utc_us"] / _US, tz=UTC)
        out.append(RequestAuditRecord.model_validate(d))
    last = rows[-1] if rows else None
    return RequestAuditPage(records=out, next_cursor=(
        f"{last['time_utc_us']}-{last['seq']}" if more and last is not None else None))


class DatabaseDelivery:
    """The datastore's own audit trail: straight into its database (no HTTP call to itself).

    ``db`` gives the app's database once its lifespan opened it; before that a batch waits
    (the trail retries it) as it would for an unreachable datastore.
    """

    def __init__(self, db: Callable[[], Database | None]) -> None:
        self._db = db

    def __call__(self, records: list[RequestAuditRecord]) -> None:
        db = self._db()
        if db is None:
            raise EmsError("the database is not open yet", code=ErrorCode.UNAVAILABLE)
        write_request_audit(db, records)


def request_audit_router() -> APIRouter:
    r = APIRouter(tags=["audit"])

    def _db(request: Request) -> Database:
        return request.app.state.db

    @r.post("/audit/requests", dependencies=[Requires(Scope.AUDIT)],
            response_model=RequestAuditWriteResult, summary="append request audit records",
            description="What a service's audit trail sends (scope `audit`, which every "
            "service's own token holds and which grants nothing else). Idempotent per "
            "record_id: records stored before are skipped and counted as duplicates.")
    async def post_request_audit(body: RequestAuditBatch, request: Request
                                 ) -> RequestAuditWriteResult:
        return await run_in_threadpool(write_request_audit, _db(request), body.records)

    @r.get("/audit/requests", dependencies=[Requires(Scope.ADMIN)],
           response_model=RequestAuditPage, summary="read request audit records",
           description="Every state-changing request of every service: who (principal, the "
           "scope the operation needs), what (method, route template, resource ids), when and "
           "the status. In time order, `start_utc ≤ time_utc < end_utc`; `next_cursor` "
           "continues a page. Needs `admin`: the trail maps every principal and resource "
           "and when each was used.")
    async def get_request_audit(
        request: Request,
        service: Annotated[str | None, Query(pattern=NAME_PATTERN)] = None,
        principal: Annotated[str | None, Query(min_length=1, max_length=64)] = None,
        method: Method | None = None,
        route: Annotated[str | None, Query(max_length=256,
                                           description="a route template, e.g. "
                                           "`/runs/{run_id}/finish`")] = None,
        resource: Annotated[str | None, Query(min_length=1, max_length=256,
                                              description="a run id, a model name, or "
                                              "name/version: records whose path names it")
                            ] = None,
        outcome: Annotated[str | None, Query(pattern=OUTCOME_PATTERN,
                                             description="a status (`409`) or a class "
                                             "(`2xx`, `4xx`, `5xx`)")] = None,
        start_utc: AwareDatetime | None = None,
        end_utc: AwareDatetime | None = None,
        cursor: Annotated[str | None, Query(pattern=CURSOR_PATTERN,
                                            description="`next_cursor` of the page before")
                          ] = None,
        limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 1000,
    ) -> RequestAuditPage:
        return await run_in_threadpool(
            read_request_audit, _db(request), service=service, principal=principal,
            method=method, route=route, resource=resource, outcome=outcome,
            start_utc=start_utc, end_utc=end_utc, cursor=cursor, limit=limit)

    return r
