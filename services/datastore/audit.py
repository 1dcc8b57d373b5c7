"""The gateway audit trail (issue #12): table ``gateway_audit`` and its endpoints.

``POST /audit`` appends records (idempotent per ``entry_id``: a retried batch stores nothing
twice); ``GET /audit`` reads them in time order, filtered by gateway, point, action and a
half-open time range.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated

import sqlalchemy as sa
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool

from services.datastore.db import Database
from services.datastore.tables import metadata
from shared.auth import Requires, Scope
from shared.schemas.audit import AuditBatch, AuditRecord, AuditWriteResult
from shared.schemas.base import AwareDatetime

gateway_audit = sa.Table(
    "gateway_audit",
    metadata,
    sa.Column("seq", sa.BigInteger().with_variant(sa.Integer, "sqlite"), primary_key=True,
              autoincrement=True),
    sa.Column("entry_id", sa.String(64), nullable=False, unique=True),
    sa.Column("gateway", sa.String(128), nullable=False),
    sa.Column("time_utc_us", sa.BigInteger, nullable=False),
    sa.Column("device", sa.String(128), nullable=False),
    sa.Column("point", sa.String(128), nullable=False),
    sa.Column("action", sa.String(64), nullable=False),
    sa.Column("requested", sa.Float, nullable=True),
    sa.Column("written", sa.Float, nullable=True),
    sa.Column("readback", sa.Float, nullable=True),
    sa.Column("confirmed", sa.Boolean, nullable=True),
    sa.Column("clamped", sa.Boolean, nullable=False),
    sa.Column("rate_limited", sa.Boolean, nullable=False),
    sa.Column("reason", sa.Text, nullable=False),
    sa.Column("error", sa.Text, nullable=True),
    sa.Index("ix_gateway_audit_gateway_time", "gateway", "time_utc_us"),
)

_US = 1_000_000


def _us(t: datetime) -> int:
    return round(t.timestamp() * _US)


def write_audit(db: Database, records: list[AuditRecord]) -> AuditWriteResult:
    """Store the records not stored yet (by entry_id), in one transaction."""
    if not records:
        return AuditWriteResult(written=0, duplicates=0)
    ids = list(dict.fromkeys(r.entry_id for r in records))
    with db.write() as conn:
        seen = set(conn.execute(sa.select(gateway_audit.c.entry_id)
                                .where(gateway_audit.c.entry_id.in_(ids))).scalars())
        rows, fresh = [], set()
        for r in records:
            if r.entry_id in seen or r.entry_id in fresh:
                continue
            fresh.add(r.entry_id)
            row = r.model_dump(exclude={"time_utc"})
            row["time_utc_us"] = _us(r.time_utc)
            rows.append(row)
        if rows:
            conn.execute(gateway_audit.insert(), rows)
    return AuditWriteResult(written=len(rows), duplicates=len(records) - len(rows))


def read_audit(db: Database, *, gateway: str | None = None, point: str | None = None,
               action: str | None = None, start_utc: datetime | None = None,
               end_utc: datetime | None = None, limit: int = 1000) -> list[AuditRecord]:
    t = gateway_audit
    q = sa.select(t)
    if gateway is not None:
        q = q.where(t.c.gateway == gateway)
    if point is not None:
        q = q.where(t.c.point == point)
    if action is not None:
        q = q.where(t.c.action == action)
    if start_utc is not None:
        q = q.where(t.c.time_utc_us >= _us(start_utc))
    if end_utc is not None:
        q = q.where(t.c.time_utc_us < _us(end_utc))
    q = q.order_by(t.c.time_utc_us, t.c.seq).limit(limit)
    with db.read() as conn:
        rows = conn.execute(q).mappings().all()
    out = []
    for row in rows:
        d = {k: row[k] for k in AuditRecord.model_fields if k != "time_utc"}
        d["time_utc"] = datetime.fromtimestamp(row["time_utc_us"] / _US, tz=UTC)
        out.append(AuditRecord.model_validate(d))
    return out


def audit_router() -> APIRouter:
    r = APIRouter(tags=["audit"])

    def _db(request: Request) -> Database:
        return request.app.state.db

    @r.post("/audit", dependencies=[Requires(Scope.CONTROL)], response_model=AuditWriteResult, summary="append gateway audit records",
            description="Idempotent per entry_id: records stored before are skipped and "
                        "counted as duplicates.")
    async def post_audit(body: AuditBatch, request: Request) -> AuditWriteResult:
        return await run_in_threadpool(write_audit, _db(request), body.records)

    @r.get("/audit", dependencies=[Requires(Scope.READ)], response_model=list[AuditRecord], summary="read gateway audit records",
           description="In time order; start_utc ≤ time_utc < end_utc.")
    async def get_audit(request: Request,
                        gateway: Annotated[str | None, Query(max_length=128)] = None,
                        point: Annotated[str | None, Query(max_length=128)] = None,
                        action: Annotated[str | None, Query(max_length=64)] = None,
                        start_utc: AwareDatetime | None = None,
                        end_utc: AwareDatetime | None = None,
                        limit: Annotated[int, Query(ge=1, le=100_000)] = 1000,
                        ) -> list[AuditRecord]:
        return await run_in_threadpool(read_audit, _db(request), gateway=gateway, point=point,
                                       action=action, start_utc=start_utc, end_utc=end_utc,
                                       limit=limit)

    return r
