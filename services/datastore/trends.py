"""The trend log (issue 29 item 7): table ``trend_samples`` and its endpoints.

``POST /trends`` appends the samples a gateway sends (``services/gateway/trends.py``); the
primary key is gateway + point + time, so a retried batch stores nothing twice (and two
writers racing with one batch neither: ``ON CONFLICT DO NOTHING``). Scope ``control``, as
the gateway's ``POST /audit``: the gateway's datastore credential holds it already for its
set-point audit, which records the same kind of fact (what the field did), whereas ``audit``
is held by every service's own token (the twin's or the page's could then write a site's
field history) and means the request trail only.

``GET /trends`` (scope ``read``) answers one point's samples in ``start ≤ time < end``: raw
when there are at most ``max_points``, else at most ``max_points`` buckets of consecutive
samples — as the page's history cuts a run's steps (:func:`shared.downsample.bucket_bounds`)
— each with its minimum, mean and maximum and the worst quality among its samples.
``GET /trends.csv`` streams the raw samples as CSV (a range of at most
``EMS_TREND_CSV_MAX_DAYS``: a bounded answer, not a dump of the table).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import Annotated

import numpy as np
import sqlalchemy as sa
from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import StreamingResponse
from sqlalchemy.dialects import postgresql, sqlite

from services.datastore.alarms import AlarmBook
from services.datastore.db import Database
from services.datastore.tables import metadata
from shared.auth import Requires, Scope
from shared.downsample import stats_buckets
from shared.errors import InvalidInput
from shared.schemas.base import AwareDatetime
from shared.schemas.gateway import Quality
from shared.schemas.trends import (
    CSV_COLUMNS,
    GATEWAY_MAX_CHARS,
    NAME_PATTERN,
    QUALITY_ORDER,
    TrendBatch,
    TrendBucket,
    TrendMode,
    TrendSample,
    TrendSeries,
    TrendWriteResult,
)
from shared.service import problem_responses

trend_samples = sa.Table(
    "trend_samples",
    metadata,
    sa.Column("gateway", sa.String(128), primary_key=True),
    sa.Column("point", sa.String(128), primary_key=True),
    sa.Column("time_utc_us", sa.BigInteger, primary_key=True, autoincrement=False),
    sa.Column("value", sa.Float, nullable=True),
    sa.Column("quality", sa.String(16), nullable=False),
    sa.Column("read_utc_us", sa.BigInteger, nullable=True),
    sa.Index("ix_trend_samples_point_time", "point", "time_utc_us"),
)

_US = 1_000_000
DEFAULT_MAX_POINTS = 1000
MAX_POINTS = 10_000
CSV_CHUNK_ROWS = 5000
CSV_MEDIA_TYPE = "text/csv; charset=utf-8"
_RANK = {q.value: i for i, q in enumerate(QUALITY_ORDER)}


def _us(t: datetime) -> int:
    return round(t.timestamp() * _US)


_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def _time(us: int) -> datetime:
    return _EPOCH + timedelta(microseconds=us)


def _time_or_none(us: int | None) -> datetime | None:
    return None if us is None else _time(us)


def write_trends(db: Database, samples: list[TrendSample],
                 alarms: AlarmBook | None = None) -> TrendWriteResult:
    """Store the samples not stored yet (by gateway, point, time), in one transaction; the
    stored ones are judged by ``alarms`` (the point-quality rule) in it."""
    if not samples:
        return TrendWriteResult(written=0, duplicates=0)
    t = trend_samples
    rows: dict[tuple[str, str, int], dict[str, object]] = {}
    for s in samples:
        key = (s.gateway, s.point, _us(s.time_utc))
        rows.setdefault(key, {"gateway": s.gateway, "point": s.point, "time_utc_us": key[2],
                              "value": s.value, "quality": s.quality.value,
                              "read_utc_us": None if s.read_utc is None else _us(s.read_utc)})
    times = [k[2] for k in rows]
    with db.write() as conn:
        seen = {tuple(r) for r in conn.execute(
            sa.select(t.c.gateway, t.c.point, t.c.time_utc_us).where(
                t.c.gateway.in_({k[0] for k in rows}), t.c.point.in_({k[1] for k in rows}),
                t.c.time_utc_us.between(min(times), max(times))))}
        fresh = [row for key, row in rows.items() if key not in seen]
        if fresh:
            dialect = postgresql if not db.is_sqlite else sqlite
            conn.execute(dialect.insert(t).on_conflict_do_nothing(), fresh)
        events = alarms.on_trends(conn, fresh) if alarms is not None else []
    if alarms is not None:
        alarms.publish(events)
    return TrendWriteResult(written=len(fresh), duplicates=len(samples) - len(fresh))


def _check_range(start: datetime, end: datetime) -> None:
    if end <= start:
        raise InvalidInput(f"end ({end.isoformat()}) must be after start "
                           f"({start.isoformat()})", field="end")


def _where(q: sa.Select, point: str, gateway: str | None, start: datetime,
           end: datetime) -> sa.Select:
    t = trend_samples
    q = q.where(t.c.point == point, t.c.time_utc_us >= _us(start), t.c.time_utc_us < _us(end))
    return q if gateway is None else q.where(t.c.gateway == gateway)


def _query(point: str, gateway: str | None, start: datetime, end: datetime) -> sa.Select:
    t = trend_samples
    q = sa.select(t.c.gateway, t.c.point, t.c.time_utc_us, t.c.value, t.c.quality,
                  t.c.read_utc_us)
    return _where(q, point, gateway, start, end).order_by(t.c.time_utc_us, t.c.gateway)


def _sample(row: sa.Row) -> TrendSample:
    return TrendSample(gateway=row.gateway, point=row.point, time_utc=_time(row.time_utc_us),
                       value=row.value, quality=Quality(row.quality),
                       read_utc=_time_or_none(row.read_utc_us))


def read_trend(db: Database, *, point: str, start: datetime, end: datetime,
               gateway: str | None = None, max_points: int = DEFAULT_MAX_POINTS) -> TrendSeries:
    """One point's samples in ``[start, end)``: raw, or bucketed beyond ``max_points``.

    The first ``max_points + 1`` samples are read whole; when there are more, a second query
    reads only time, value and the quality's rank (computed by the database) — a year of
    one-minute samples is half a million rows."""
    _check_range(start, end)
    t = trend_samples
    with db.read() as conn:
        rows = conn.execute(_query(point, gateway, start, end).limit(max_points + 1)).all()
        if len(rows) <= max_points:
            return TrendSeries(point=point, gateway=gateway, start_utc=start, end_utc=end,
                               n_samples=len(rows), mode=TrendMode.raw,
                               samples=[_sample(r) for r in rows])
        rank = sa.case(_RANK, value=t.c.quality, else_=len(QUALITY_ORDER) - 1)
        q = _where(sa.select(t.c.time_utc_us, t.c.value, rank), point, gateway, start, end)
        cols = list(zip(*conn.execute(q.order_by(t.c.time_utc_us, t.c.gateway)).all(),
                        strict=True))
    times = np.array(cols[0], dtype=np.int64)
    values = np.array(cols[1], dtype=float)          # None (never read) → NaN
    ranks = np.array(cols[2], dtype=np.int64)
    b = stats_buckets(values, max_points)
    worst = np.maximum.reduceat(ranks, b.first)

    def num(x: float) -> float | None:
        return None if np.isnan(x) else float(x)

    buckets = [TrendBucket(start_utc=_time(int(times[f])), end_utc=_time(int(times[la])),
                           samples=int(c), values=int(nv), min=num(lo), mean=num(mu),
                           max=num(hi), quality=QUALITY_ORDER[int(w)])
               for f, la, c, nv, lo, mu, hi, w in zip(b.first, b.last, b.count, b.n_values,
                                                      b.min, b.mean, b.max, worst,
                                                      strict=True)]
    return TrendSeries(point=point, gateway=gateway, start_utc=start, end_utc=end,
                       n_samples=len(times), mode=TrendMode.buckets,
                       samples_per_bucket=b.bucket_steps, buckets=buckets)


def _csv_text(row: tuple[object, ...]) -> str:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow(row)
    return buf.getvalue()


def _iso(us: int | None) -> str:
    return "" if us is None else _time(us).isoformat().replace("+00:00", "Z")


def stream_trend_csv(db: Database, *, point: str, start: datetime, end: datetime,
                     gateway: str | None = None) -> Iterator[str]:
    """The raw samples as CSV text (header first), read from the database in chunks."""
    yield _csv_text(CSV_COLUMNS)
    with db.read() as conn:
        result = conn.execution_options(stream_results=True).execute(
            _query(point, gateway, start, end))
        while chunk := result.fetchmany(CSV_CHUNK_ROWS):
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            for r in chunk:
                w.writerow((r.gateway, r.point, _iso(r.time_utc_us),
                            "" if r.value is None else repr(float(r.value)), r.quality,
                            _iso(r.read_utc_us)))
            yield buf.getvalue()


Point = Annotated[str, Query(pattern=NAME_PATTERN, description="the point id, e.g. "
                             "`theta_degc[hall_a]` (an unknown one: no samples)")]
Gateway = Annotated[str | None, Query(min_length=1, max_length=GATEWAY_MAX_CHARS,
                                      description="only this gateway's samples")]
Start = Annotated[AwareDatetime, Query(description="start of the range (inclusive)")]
End = Annotated[AwareDatetime, Query(description="end of the range (exclusive); after start")]


def trends_router(csv_max_days: float) -> APIRouter:
    r = APIRouter(tags=["trends"])

    def _db(request: Request) -> Database:
        return request.app.state.db

    @r.post("/trends", dependencies=[Requires(Scope.CONTROL)], response_model=TrendWriteResult,
            summary="append trend samples (a gateway's)",
            description="Idempotent per gateway + point + time: samples stored before are "
            "skipped and counted as duplicates. Scope `control`, the gateway's as for "
            "`POST /audit`.")
    async def post_trends(body: TrendBatch, request: Request) -> TrendWriteResult:
        return await run_in_threadpool(write_trends, _db(request), body.samples,
                                       getattr(request.app.state, "alarms", None))

    @r.get("/trends", dependencies=[Requires(Scope.READ)], response_model=TrendSeries,
           summary="one point's trend over a range, downsampled when long",
           description="Samples with `start ≤ time_utc < end`, in time order. At most "
           "`max_points` samples: all of them (`mode` raw); more: at most `max_points` "
           "buckets of consecutive samples, as the page's history cuts a run (`mode` "
           "buckets), each with the times of its first and last sample, its minimum, mean "
           "and maximum (null samples left out; all null: null) and the worst quality of "
           "its samples (good < stale < out_of_range < comm_fail). An unknown point has no "
           "samples; `end` not after `start`: 422.")
    async def get_trends(request: Request, point: Point, start: Start, end: End,
                         gateway: Gateway = None,
                         max_points: Annotated[int, Query(ge=1, le=MAX_POINTS)] =
                         DEFAULT_MAX_POINTS) -> TrendSeries:
        _check_range(start, end)
        return await run_in_threadpool(read_trend, _db(request), point=point, start=start,
                                       end=end, gateway=gateway, max_points=max_points)

    @r.get("/trends.csv", dependencies=[Requires(Scope.READ)],
           summary="one point's raw trend samples as CSV",
           description="Streams the samples of `GET /trends` undownsampled, header "
           f"`{','.join(CSV_COLUMNS)}`; times RFC 3339 UTC, an empty field is null. A range "
           f"longer than {csv_max_days:g} days (`EMS_TREND_CSV_MAX_DAYS`) is refused "
           "(422): ask for shorter ranges, or `GET /trends` downsampled.",
           response_class=Response,
           responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}},
                            "description": "the samples as CSV"}, **problem_responses()})
    async def get_trends_csv(request: Request, point: Point, start: Start, end: End,
                             gateway: Gateway = None) -> Response:
        _check_range(start, end)
        if (end - start) > timedelta(days=csv_max_days):
            raise InvalidInput(f"a CSV export covers at most {csv_max_days:g} days "
                               f"(EMS_TREND_CSV_MAX_DAYS); {start.isoformat()} to "
                               f"{end.isoformat()} is {(end - start).total_seconds() / 86400:.4g}"
                               " days: ask for shorter ranges, or GET /trends downsampled",
                               field="end")
        return StreamingResponse(
            stream_trend_csv(_db(request), point=point, start=start, end=end, gateway=gateway),
            media_type=CSV_MEDIA_TYPE)

    return r
