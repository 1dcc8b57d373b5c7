"""Alarms (issue 30 item 1): evaluated where the records arrive, in the datastore.

The datastore holds the steps and the trend samples, so it judges them as they are stored,
in the same transaction: :class:`AlarmBook` turns each stored batch into observations (one
per rule, subject and record: is the condition there?), runs them through
:func:`evaluate` against the last state of each condition (table ``alarm_conditions``: since
when the condition holds, the last record judged, the open alarm) and writes the raised and
cleared alarms (table ``alarms``). Only what came in is read: a batch costs one select of its
sources' conditions, not a scan of history.

Rules (the building's ``alarms`` section, :class:`shared.building.Alarms`):

* ``zone_band`` (warning): a building zone outside ``ocp.theta_set_degc`` ± ``zone_band_k``
  for at least ``zone_delay_s``;
* ``server_band`` (critical): a server zone outside ``ocp.server_band_degc`` ± ``server_margin_k``;
* ``point_quality`` (warning): a trend sample ``stale`` or ``comm_fail``;
* ``degraded_cycle`` (warning): a step with a degraded flag other than ``solver_failed``;
* ``solver_failed`` (critical): a step whose solve failed (its ``solver_failed`` flag).

A record older than the last one judged for its condition (a late or re-sent batch) is not
judged again: the conditions move forward in time only.

``GET /alarms`` (scope ``read``) lists them; ``POST /alarms/{alarm_id}/ack`` (``operate``)
records who acknowledged and when — the request audit trail's record of that POST names
the alarm id (its path). The webhook (:class:`AlarmWebhook`) gets each raise and clear.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

import httpx
import sqlalchemy as sa
from fastapi import APIRouter, Path, Query, Request
from fastapi.concurrency import run_in_threadpool
from sqlalchemy.engine import Connection

from services.datastore import codec
from services.datastore.db import Database
from services.datastore.tables import metadata
from shared.auth import Requires, Scope
from shared.batch_queue import BatchQueue
from shared.building import Building, ZoneKind
from shared.errors import NotFound
from shared.schemas.alarms import Alarm, AlarmEvent, AlarmRule, Severity
from shared.schemas.base import AwareDatetime
from shared.schemas.datastore import StepRecord
from shared.service import problem_responses

log = logging.getLogger("resems.datastore.alarms")

alarms_table = sa.Table(
    "alarms",
    metadata,
    sa.Column("alarm_id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("rule", sa.String(32), nullable=False),
    sa.Column("subject", sa.String(128), nullable=False),
    sa.Column("source", sa.String(140), nullable=False),
    sa.Column("run_id", sa.String(64), nullable=True),
    sa.Column("severity", sa.String(16), nullable=False),
    sa.Column("text", sa.Text, nullable=False),
    sa.Column("start_utc_us", sa.BigInteger, nullable=False),
    sa.Column("since_utc_us", sa.BigInteger, nullable=False),
    sa.Column("end_utc_us", sa.BigInteger, nullable=True),
    sa.Column("acked_by", sa.String(64), nullable=True),
    sa.Column("acked_utc_us", sa.BigInteger, nullable=True),
    sa.Index("ix_alarms_end", "end_utc_us"),
    sa.Index("ix_alarms_run", "run_id"),
)

alarm_conditions = sa.Table(
    "alarm_conditions",
    metadata,
    sa.Column("rule", sa.String(32), primary_key=True),
    sa.Column("subject", sa.String(128), primary_key=True),
    sa.Column("source", sa.String(140), primary_key=True),
    sa.Column("since_utc_us", sa.BigInteger, nullable=True),
    sa.Column("last_utc_us", sa.BigInteger, nullable=False),
    sa.Column("alarm_id", sa.Integer, nullable=True),
)

_UPDATE_CONDITION = alarm_conditions.update().where(
    alarm_conditions.c.rule == sa.bindparam("b_rule"),
    alarm_conditions.c.subject == sa.bindparam("b_subject"),
    alarm_conditions.c.source == sa.bindparam("b_source"))

SEVERITY: dict[AlarmRule, Severity] = {
    AlarmRule.zone_band: Severity.warning,
    AlarmRule.server_band: Severity.critical,
    AlarmRule.point_quality: Severity.warning,
    AlarmRule.degraded_cycle: Severity.warning,
    AlarmRule.solver_failed: Severity.critical,
}
BAD_QUALITIES = frozenset({"stale", "comm_fail"})
SOLVER_FLAG = "solver_failed"
CYCLE = "cycle"
LIST_LIMIT = 1000
_US = 1_000_000

Key = tuple[str, str, str]
"""(rule, subject, source) of one condition."""


@dataclass(frozen=True)
class Observation:
    """One record's verdict on one condition: ``bad`` is whether the condition holds."""

    rule: AlarmRule
    subject: str
    source: str
    run_id: str | None
    time_us: int
    bad: bool
    text: str = ""

    @property
    def key(self) -> Key:
        return (self.rule.value, self.subject, self.source)


@dataclass
class ConditionState:
    since_us: int | None
    """When the current spell of the condition began (None: it does not hold)."""
    last_us: int
    """The last record judged."""
    active: bool
    """An alarm of it is open."""


@dataclass(frozen=True)
class Raised:
    obs: Observation
    since_us: int


@dataclass(frozen=True)
class Cleared:
    key: Key
    end_us: int


def evaluate(states: dict[Key, ConditionState], observations: Iterable[Observation],
             delays_s: dict[AlarmRule, float]) -> list[Raised | Cleared]:
    """Move ``states`` (in place) through ``observations`` in time order; the raises and
    clears that happened, in order. A condition raises once it has held for its rule's
    delay (``now − since ≥ delay``), and clears at the first observation without it."""
    events: list[Raised | Cleared] = []
    for obs in sorted(observations, key=lambda o: o.time_us):
        st = states.get(obs.key)
        if st is not None and obs.time_us <= st.last_us:
            continue                        # judged before (a late or re-sent record)
        if st is None:
            st = states[obs.key] = ConditionState(since_us=None, last_us=obs.time_us,
                                                  active=False)
        st.last_us = obs.time_us
        if obs.bad:
            if st.since_us is None:
                st.since_us = obs.time_us
            if not st.active and obs.time_us - st.since_us >= delays_s[obs.rule] * _US:
                st.active = True
                events.append(Raised(obs, st.since_us))
        else:
            st.since_us = None
            if st.active:
                st.active = False
                events.append(Cleared(obs.key, obs.time_us))
    return events


def step_observations(building: Building, run_id: str,
                      records: Iterable[StepRecord]) -> list[Observation]:
    """What each step says about the zone, server, degraded and solver rules."""
    rules, ocp = building.alarms, building.ocp
    ref, band = ocp.theta_set_degc, rules.zone_band_k
    s_lo, s_hi = ocp.server_band_degc
    margin = rules.server_margin_k
    out: list[Observation] = []
    for rec in records:
        t = codec.to_us(rec.time_utc)
        for zone, theta in zip(building.zones, rec.theta_degc, strict=True):
            if zone.kind is ZoneKind.building:
                dev = theta - ref
                out.append(Observation(
                    AlarmRule.zone_band, zone.name, run_id, run_id, t, abs(dev) > band,
                    f"{zone.name} at {theta:.1f} °C, {dev:+.1f} K from its reference "
                    f"{ref:g} °C (band ±{band:g} K)"))
            else:
                out.append(Observation(
                    AlarmRule.server_band, zone.name, run_id, run_id, t,
                    not s_lo - margin <= theta <= s_hi + margin,
                    f"server zone {zone.name} at {theta:.1f} °C, outside its band "
                    f"{s_lo:g}–{s_hi:g} °C (± {margin:g} K)"))
        solver = [d for d in rec.degraded if d.split(":", 1)[0] == SOLVER_FLAG]
        other = [d for d in rec.degraded if d.split(":", 1)[0] != SOLVER_FLAG]
        out.append(Observation(AlarmRule.solver_failed, CYCLE, run_id, run_id, t, bool(solver),
                               f"step {rec.step}: {solver[0] if solver else ''}"))
        out.append(Observation(AlarmRule.degraded_cycle, CYCLE, run_id, run_id, t, bool(other),
                               f"step {rec.step} degraded: {'; '.join(other)}"))
    return out


def trend_observations(rows: Iterable[dict[str, Any]]) -> list[Observation]:
    """What each stored trend sample (a ``trend_samples`` row) says about its point."""
    return [Observation(AlarmRule.point_quality, str(r["point"]), f"gateway:{r['gateway']}",
                        None, int(r["time_utc_us"]), r["quality"] in BAD_QUALITIES,
                        f"point {r['point']} of gateway {r['gateway']} is {r['quality']}")
            for r in rows]


def _alarm(row: Any) -> Alarm:
    m = row._mapping
    return Alarm(alarm_id=m["alarm_id"], rule=AlarmRule(m["rule"]), subject=m["subject"],
                 source=m["source"], run_id=m["run_id"], severity=Severity(m["severity"]),
                 text=m["text"], start_utc=codec.from_us(m["start_utc_us"]),
                 condition_since_utc=codec.from_us(m["since_utc_us"]),
                 end_utc=None if m["end_utc_us"] is None else codec.from_us(m["end_utc_us"]),
                 active=m["end_utc_us"] is None, acked_by=m["acked_by"],
                 acked_utc=None if m["acked_utc_us"] is None
                 else codec.from_us(m["acked_utc_us"]))


class AlarmBook:
    """The alarm rules of one building on one database; ``notify`` gets each event once its
    transaction has committed (the webhook's queue)."""

    def __init__(self, building: Building,
                 notify: Callable[[AlarmEvent], None] | None = None) -> None:
        self.building = building
        a = building.alarms
        self.delays_s = {AlarmRule.zone_band: a.zone_delay_s,
                         AlarmRule.server_band: a.server_delay_s,
                         AlarmRule.point_quality: a.point_delay_s,
                         AlarmRule.degraded_cycle: a.degraded_delay_s,
                         AlarmRule.solver_failed: a.solver_delay_s}
        self.notify = notify

    def on_steps(self, conn: Connection, run_id: str,
                 records: Sequence[StepRecord]) -> list[AlarmEvent]:
        return self._apply(conn, step_observations(self.building, run_id, records))

    def on_trends(self, conn: Connection, rows: Sequence[dict[str, Any]]) -> list[AlarmEvent]:
        return self._apply(conn, trend_observations(rows))

    def publish(self, events: Sequence[AlarmEvent]) -> None:
        """Hand committed events to ``notify`` (never blocks: it queues)."""
        if self.notify is not None:
            for e in events:
                self.notify(e)

    def _apply(self, conn: Connection, observations: list[Observation]) -> list[AlarmEvent]:
        """Judge, write the alarms and the conditions' states; the events (only when there is
        someone to tell: ``notify``)."""
        if not observations:
            return []
        c = alarm_conditions
        sources = {o.source for o in observations}
        stored = {(r.rule, r.subject, r.source): r for r in conn.execute(
            sa.select(c).where(c.c.source.in_(sources)))}
        states = {k: ConditionState(r.since_utc_us, r.last_utc_us, r.alarm_id is not None)
                  for k, r in stored.items()}
        open_ids = {k: r.alarm_id for k, r in stored.items() if r.alarm_id is not None}
        events: list[AlarmEvent] = []
        for ev in evaluate(states, observations, self.delays_s):
            if isinstance(ev, Raised):
                o = ev.obs
                made = conn.execute(alarms_table.insert().values(
                    rule=o.rule.value, subject=o.subject, source=o.source, run_id=o.run_id,
                    severity=SEVERITY[o.rule].value, text=o.text[:2000],
                    start_utc_us=o.time_us, since_utc_us=ev.since_us)).inserted_primary_key
                assert made is not None
                alarm_id = int(made[0])
                open_ids[o.key] = alarm_id
                if self.notify is not None:
                    events.append(self._event("raised", conn, alarm_id))
            else:
                alarm_id = open_ids.pop(ev.key)
                conn.execute(alarms_table.update().where(
                    alarms_table.c.alarm_id == alarm_id).values(end_utc_us=ev.end_us))
                if self.notify is not None:
                    events.append(self._event("cleared", conn, alarm_id))
        updates: list[dict[str, Any]] = []
        inserts: list[dict[str, Any]] = []
        for key in {o.key for o in observations}:
            st = states[key]
            values = {"since_utc_us": st.since_us, "last_utc_us": st.last_us,
                      "alarm_id": open_ids.get(key)}
            if key in stored:
                updates.append({"b_rule": key[0], "b_subject": key[1], "b_source": key[2],
                                **values})
            else:
                inserts.append({"rule": key[0], "subject": key[1], "source": key[2], **values})
        if updates:     # one executemany each: a cycle's record touches a dozen conditions
            conn.execute(_UPDATE_CONDITION, updates)
        if inserts:
            conn.execute(c.insert(), inserts)
        return events

    @staticmethod
    def _event(kind: Literal["raised", "cleared"], conn: Connection,
               alarm_id: int) -> AlarmEvent:
        row = conn.execute(sa.select(alarms_table).where(
            alarms_table.c.alarm_id == alarm_id)).one()
        return AlarmEvent(event_id=uuid.uuid4().hex, event=kind, alarm=_alarm(row))


def list_alarms(db: Database, *, active: bool | None = None, run_id: str | None = None,
                since: datetime | None = None, limit: int = LIST_LIMIT) -> list[Alarm]:
    """Newest first. ``since``: the alarms still active at or after it (ended then or later,
    or not ended)."""
    t = alarms_table
    q = sa.select(t)
    if active is True:
        q = q.where(t.c.end_utc_us.is_(None))
    elif active is False:
        q = q.where(t.c.end_utc_us.is_not(None))
    if run_id is not None:
        q = q.where(t.c.run_id == run_id)
    if since is not None:
        q = q.where(sa.or_(t.c.end_utc_us.is_(None), t.c.end_utc_us >= codec.to_us(since)))
    with db.read() as conn:
        rows = conn.execute(q.order_by(t.c.start_utc_us.desc(), t.c.alarm_id.desc())
                            .limit(limit)).all()
    return [_alarm(r) for r in rows]


def acknowledge(db: Database, alarm_id: int, principal: str,
                now: datetime | None = None) -> Alarm:
    """Record who acknowledged the alarm and when; the first acknowledgement stays (a second
    one — a retry, another operator — answers the alarm as it is)."""
    t = alarms_table
    now_us = codec.to_us(now or datetime.now(UTC))
    with db.write() as conn:
        row = conn.execute(sa.select(t).where(t.c.alarm_id == alarm_id)).first()
        if row is None:
            raise NotFound(f"no alarm {alarm_id}", alarm_id=alarm_id)
        if row.acked_by is None:
            conn.execute(t.update().where(t.c.alarm_id == alarm_id)
                         .values(acked_by=principal[:64], acked_utc_us=now_us))
        row = conn.execute(sa.select(t).where(t.c.alarm_id == alarm_id)).one()
    return _alarm(row)


class _HideUrl(logging.Filter):
    """Keeps the webhook's URL (which may carry a token) out of httpx's request log line."""

    def __init__(self, url: str) -> None:
        super().__init__()
        self.url = url

    def filter(self, record: logging.LogRecord) -> bool:
        if self.url in record.getMessage():
            record.msg = record.getMessage().replace(self.url, "<EMS_ALARM_WEBHOOK_URL>")
            record.args = None
        return True


class AlarmWebhook:
    """``EMS_ALARM_WEBHOOK_URL``: each raise and clear POSTed as JSON ``{"events": [...]}``
    through a :class:`~shared.batch_queue.BatchQueue` — a receiver that is down delays the
    events (retried with backoff, ``event_id`` kept), never blocks a write, loses nothing
    unless 10,000 wait. The URL is never logged (it may hold a token)."""

    def __init__(self, url: str, *, timeout_s: float = 5.0, flush_s: float = 0.5,
                 max_backoff_s: float = 30.0) -> None:
        self._url = url
        self._timeout_s = timeout_s
        self._filter = _HideUrl(url)
        logging.getLogger("httpx").addFilter(self._filter)
        self.queue: BatchQueue[AlarmEvent] = BatchQueue(
            "alarm webhook", self._deliver, key=lambda e: e.event_id,
            target="EMS_ALARM_WEBHOOK_URL", flush_s=flush_s, max_backoff_s=max_backoff_s)

    def __call__(self, event: AlarmEvent) -> None:
        self.queue.record(event)

    def _deliver(self, batch: list[AlarmEvent]) -> None:
        body = {"events": [e.model_dump(mode="json") for e in batch]}
        try:
            resp = httpx.post(self._url, json=body, timeout=self._timeout_s)
        except httpx.HTTPError as exc:   # the message may name the URL: only its type
            raise OSError(f"alarm webhook unreachable ({type(exc).__name__})") from None
        if resp.status_code >= 300:
            raise OSError(f"alarm webhook answered {resp.status_code}")

    def close(self) -> None:
        self.queue.close()
        logging.getLogger("httpx").removeFilter(self._filter)


def alarms_router() -> APIRouter:
    r = APIRouter(tags=["alarms"])

    def _db(request: Request) -> Database:
        return request.app.state.db

    @r.get("/alarms", dependencies=[Requires(Scope.READ)], response_model=list[Alarm],
           summary="alarms, newest first",
           description="`active=true` the open ones, `false` the ended ones; `run_id` one "
           "run's; `since` those still active at or after it. Rules, delays and severities: "
           "the building description's `alarms` section.")
    async def get_alarms(request: Request, active: bool | None = None,
                         run_id: Annotated[str | None, Query(
                             pattern=r"^[A-Za-z0-9_.-]{1,64}$")] = None,
                         since: Annotated[AwareDatetime | None, Query()] = None,
                         limit: Annotated[int, Query(ge=1, le=LIST_LIMIT)] = LIST_LIMIT,
                         ) -> list[Alarm]:
        return await run_in_threadpool(list_alarms, _db(request), active=active,
                                       run_id=run_id, since=since, limit=limit)

    @r.post("/alarms/{alarm_id}/ack", dependencies=[Requires(Scope.OPERATE)],
            response_model=Alarm, summary="acknowledge an alarm",
            description="Records the principal and the time; the first acknowledgement "
            "stays. It does not end the alarm: the condition's going does.",
            responses=problem_responses(404))
    async def ack(request: Request,
                  alarm_id: Annotated[int, Path(ge=1, le=2**31 - 1)]) -> Alarm:
        principal = getattr(request.state, "principal", None)
        name = getattr(principal, "name", "anonymous")
        return await run_in_threadpool(acknowledge, _db(request), alarm_id, name)

    return r
