"""The datastore's domain operations on a :class:`~services.datastore.db.Database`.

Raises ``shared.errors`` types; knows nothing of HTTP. The app is a thin layer over this.
"""

from __future__ import annotations

import hashlib
import json
import uuid
from collections.abc import Sequence
from datetime import UTC, datetime
from functools import cache
from typing import Any
from zoneinfo import available_timezones

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection

from services.datastore import codec
from services.datastore.alarms import AlarmBook
from services.datastore.db import Database
from services.datastore.rules import RecordRules
from services.datastore.tables import runs, step_horizons, steps
from services.datastore.training import StepArrays, months_before, training_rows
from shared.errors import Conflict, InvalidInput, NotFound
from shared.schemas.alarms import AlarmEvent
from shared.schemas.base import TIME_MIN_UTC
from shared.schemas.datastore import (
    N_STEPS_KEY,
    SIM_START_KEY,
    Run,
    RunCreate,
    RunPeriod,
    RunStatus,
    RunStatusInfo,
    RunUpdate,
    StepBatchResult,
    StepRecord,
    TrainingData,
    TrainingQuery,
    period_keys,
    run_period,
    year_window_utc,
)
from shared.schemas.estimator import BUILDING_FEATURES

HORIZON_KEYS = frozenset({"eps_tilde_horizon", "eps_tilde_horizon_rows"})
INSERT_CHUNK_ROWS = 500  # rows per executemany call: bounded memory, few round trips
CONFLICT_STEPS_SHOWN = 10
TRAINING_PAD_STEPS = 3  # read around a window: lags j−1, j−2 before, target j+1 after
WRITE_RETRIES = 3  # a concurrent first insert of the same step (PostgreSQL race) is retried


# A run's status only moves forward (DESIGN §10); failed → running is a resume. Setting the
# status a run already has is a no-op (a retried request).
STATUS_MOVES: dict[RunStatus, frozenset[RunStatus]] = {
    RunStatus.created: frozenset({RunStatus.running}),
    RunStatus.running: frozenset({RunStatus.finished, RunStatus.failed}),
    RunStatus.failed: frozenset({RunStatus.running}),
    RunStatus.finished: frozenset(),
}


def check_status_move(run_id: str, current: RunStatus, new: RunStatus) -> None:
    """Raise :class:`Conflict` unless ``current → new`` is a move of :data:`STATUS_MOVES`."""
    if new is current or new in STATUS_MOVES[current]:
        return
    allowed = sorted(s.value for s in STATUS_MOVES[current])
    raise Conflict(f"run {run_id!r} is {current.value}; its status cannot become {new.value} "
                   f"(allowed: {', '.join(allowed) or 'none, a finished run is final'})",
                   field="status", run_id=run_id, status_now=current.value)


def _now_us() -> int:
    return codec.to_us(datetime.now(UTC))


def _time_text(us: int) -> str:
    """ISO text of a time, or its µs count where it lies outside the calendar (years 1–9999)."""
    try:
        return codec.iso_utc(us)
    except (OverflowError, ValueError):
        return f"{us} µs after 1970-01-01T00:00:00Z"


def period_keys_or_invalid(config: dict[str, Any]) -> dict[str, Any]:
    """:func:`~shared.schemas.datastore.period_keys`, a bad key as a 422 naming it."""
    try:
        return period_keys(config)
    except ValueError as exc:
        key = str(exc).split(":", 1)[0]
        raise InvalidInput(str(exc), field=key) from None


def _checked_period(config: dict[str, Any]) -> RunPeriod | None:
    period_keys_or_invalid(config)
    return run_period(config)


@cache
def _known_timezones() -> frozenset[str]:
    """The IANA zones of the system's (or tzdata's) database, read once."""
    return frozenset(available_timezones())


def _create_hash(body: RunCreate) -> str:
    content = body.model_dump(mode="json", exclude={"run_id"})
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _run_from_row(row: Any) -> Run:
    m = row._mapping
    return Run(
        run_id=m["run_id"], scenario=m["scenario"], year=m["year"], dataset=m["dataset"],
        building_fingerprint=m["building_fingerprint"], code_version=m["code_version"],
        config=m["config"], status=RunStatus(m["status"]), last_step=m["last_step"],
        created_utc=codec.from_us(m["created_utc_us"]),
        updated_utc=codec.from_us(m["updated_utc_us"]),
    )


def _full_steps() -> sa.Select:
    """Whole records: steps with their horizon (if any)."""
    joined = steps.outerjoin(step_horizons, sa.and_(step_horizons.c.run_id == steps.c.run_id,
                                                    step_horizons.c.step == steps.c.step))
    return sa.select(steps, step_horizons.c.eps_tilde_horizon,
                     step_horizons.c.eps_tilde_horizon_rows).select_from(joined)


def _step_range(q: sa.Select, start_step: int | None, end_step: int | None,
                start_utc: datetime | None, end_utc: datetime | None) -> sa.Select:
    """Half-open ranges: start ≤ x < end on the step index and/or the step's UTC time."""
    if start_step is not None:
        q = q.where(steps.c.step >= start_step)
    if end_step is not None:
        q = q.where(steps.c.step < end_step)
    if start_utc is not None:
        q = q.where(steps.c.time_utc_us >= codec.to_us(start_utc))
    if end_utc is not None:
        q = q.where(steps.c.time_utc_us < codec.to_us(end_utc))
    return q


# The write path's statements, built once: building a SQLAlchemy expression per call cost more
# CPU than executing a cached one (issue 13). Bind names are prefixed: an UPDATE reserves its
# columns' names.
_RUN_FOR_WRITE = (sa.select(runs.c.last_step, runs.c.status)
                  .where(runs.c.run_id == sa.bindparam("b_run_id")).with_for_update())
_RUN_AXIS = sa.select(runs.c.year, runs.c.config).where(runs.c.run_id == sa.bindparam("b_run_id"))
_STORED_FROM = (sa.select(steps.c.step, steps.c.content_hash)
                .where(steps.c.run_id == sa.bindparam("b_run_id"),
                       steps.c.step >= sa.bindparam("lo"))
                .order_by(steps.c.step))
_STORED_IN = _STORED_FROM.where(steps.c.step <= sa.bindparam("hi"))
_FIRST_STEP = (sa.select(steps.c.step, steps.c.time_utc_us)
               .where(steps.c.run_id == sa.bindparam("b_run_id"))
               .order_by(steps.c.step).limit(1))
_ALL_STEPS = (sa.select(steps.c.step).where(steps.c.run_id == sa.bindparam("b_run_id"))
              .order_by(steps.c.step))
_STEPS_AFTER = _ALL_STEPS.where(steps.c.step > sa.bindparam("after"))
_SET_LAST_STEP = (runs.update().where(runs.c.run_id == sa.bindparam("b_run_id"))
                  .values(last_step=sa.bindparam("b_last_step"),
                          updated_utc_us=sa.bindparam("b_now_us")))


def contiguous_end(stored_steps: Sequence[int], after: int | None) -> int | None:
    """The last step of the run of consecutive integers continuing ``after`` (sorted input).

    With ``after`` None the run starts at the first stored step.
    """
    last = after
    for s in stored_steps:
        if last is None or s == last + 1:
            last = s
        elif s > last + 1:
            break
    return last


class Store:
    def __init__(self, db: Database, *, default_timezone: str, rules: RecordRules,
                 alarms: AlarmBook | None = None) -> None:
        self.db = db
        self.alarms = alarms
        """Judges each batch's new steps in its transaction (issue 30); None: no alarms."""
        self.default_timezone = default_timezone
        self.rules = rules
        self.step_us = rules.ts_s * codec.US_PER_S
        self._run_start_us: dict[str, int] = {}   # see _time_axis
        self._run_axis: dict[str, tuple[int, RunPeriod | None]] = {}   # see _axis_of

    # ---- runs -------------------------------------------------------------------------

    def create_run(self, body: RunCreate) -> tuple[Run, bool]:
        """Create a run; (run, created). The same id with other content is a 409."""
        run_id = body.run_id or f"{body.scenario}-{body.year}-{uuid.uuid4().hex[:12]}"
        period = _checked_period(body.config)
        if period is not None:
            lo, hi = year_window_utc(body.year)
            if not lo <= period.start_utc < hi:
                raise InvalidInput(f"config.{SIM_START_KEY} {period.start_utc.isoformat()} lies "
                                   f"outside the run's year {body.year} ± 1",
                                   field=f"config.{SIM_START_KEY}")
        digest = _create_hash(body)
        now = _now_us()
        for _ in range(WRITE_RETRIES):
            try:
                with self.db.write() as conn:
                    existing = conn.execute(
                        sa.select(runs).where(runs.c.run_id == run_id)).first()
                    if existing is None:
                        conn.execute(runs.insert().values(
                            run_id=run_id, scenario=body.scenario, year=body.year,
                            dataset=body.dataset, building_fingerprint=body.building_fingerprint,
                            code_version=body.code_version, config=body.config,
                            status=RunStatus.created.value, last_step=None, create_hash=digest,
                            created_utc_us=now, updated_utc_us=now))
                        created = True
                    elif existing._mapping["create_hash"] != digest:
                        raise Conflict(f"run {run_id!r} exists with different content",
                                       run_id=run_id)
                    else:
                        created = False
                return self.get_run(run_id), created
            except sa.exc.IntegrityError:  # created concurrently: compare on the next pass
                continue
        raise Conflict(f"run {run_id!r} is being created concurrently; retry", run_id=run_id)

    def get_run(self, run_id: str) -> Run:
        with self.db.read() as conn:
            row = conn.execute(sa.select(runs).where(runs.c.run_id == run_id)).first()
        if row is None:
            raise NotFound(f"no run {run_id!r}", run_id=run_id)
        return _run_from_row(row)

    def list_runs(self, scenario: str | None = None, year: int | None = None,
                  status: RunStatus | None = None) -> list[Run]:
        q = sa.select(runs).order_by(runs.c.created_utc_us, runs.c.run_id)
        if scenario is not None:
            q = q.where(runs.c.scenario == scenario)
        if year is not None:
            q = q.where(runs.c.year == year)
        if status is not None:
            q = q.where(runs.c.status == status.value)
        with self.db.read() as conn:
            return [_run_from_row(r) for r in conn.execute(q)]

    def update_run(self, run_id: str, body: RunUpdate) -> Run:
        """Set status and/or config. The status only moves forward (:data:`STATUS_MOVES`);
        a finished run is final, its configuration included (409, nothing changes)."""
        with self.db.write() as conn:
            row = conn.execute(sa.select(runs.c.status, runs.c.config)
                               .where(runs.c.run_id == run_id).with_for_update()).first()
            if row is None:
                raise NotFound(f"no run {run_id!r}", run_id=run_id)
            current = RunStatus(row.status)
            values: dict[str, Any] = {}
            if body.status is not None:
                check_status_move(run_id, current, body.status)
                if body.status is not current:
                    if body.status is RunStatus.finished:
                        self._check_complete(conn, run_id, row.config)
                    values["status"] = body.status.value
            if body.config is not None and body.config != row.config:
                if current is RunStatus.finished:
                    raise Conflict(f"run {run_id!r} is finished; its config is final",
                                   field="config", run_id=run_id, status_now=current.value)
                period_keys_or_invalid(body.config)
                for key in (SIM_START_KEY, N_STEPS_KEY):
                    if body.config.get(key) != (row.config or {}).get(key):
                        raise Conflict(f"run {run_id!r}: config.{key} is fixed when the run is "
                                       f"created (its period); nothing changed",
                                       field=f"config.{key}", run_id=run_id)
                values["config"] = body.config
            if values:
                values["updated_utc_us"] = _now_us()
                conn.execute(runs.update().where(runs.c.run_id == run_id).values(**values))
        return self.get_run(run_id)

    def _check_complete(self, conn: Connection, run_id: str, config: dict[str, Any] | None
                        ) -> None:
        """A run is finished only with its steps: every one of a simulated run's ``n_steps``
        (its steps 0..n−1; no other is stored), else at least one (409 naming ``status``)."""
        n = conn.execute(sa.select(sa.func.count()).select_from(steps)
                         .where(steps.c.run_id == run_id)).scalar_one()
        period = run_period(config)
        need = 1 if period is None else period.n_steps
        if n < need:
            what = (f"{n} of its {need} steps ({N_STEPS_KEY} in its config)" if period
                    else "no step")
            raise Conflict(f"run {run_id!r} has {what}; it cannot be finished",
                           field="status", run_id=run_id, n_steps=n, needed_steps=need)

    def run_status(self, run_id: str) -> RunStatusInfo:
        with self.db.read() as conn:
            row = conn.execute(sa.select(runs.c.status, runs.c.last_step)
                               .where(runs.c.run_id == run_id)).first()
            if row is None:
                raise NotFound(f"no run {run_id!r}", run_id=run_id)
            n, latest = conn.execute(sa.select(sa.func.count(), sa.func.max(steps.c.step))
                                     .where(steps.c.run_id == run_id)).one()
        return RunStatusInfo(run_id=run_id, status=RunStatus(row.status),
                             last_step=row.last_step, n_steps=n, latest_step=latest)

    # ---- steps: writes ----------------------------------------------------------------

    def write_steps(self, run_id: str, records: Sequence[StepRecord]) -> StepBatchResult:
        """Store a batch all or nothing: known steps with equal content are no-ops, with other
        content a 409 naming them (and nothing is written)."""
        for i, rec in enumerate(records):
            self.rules.check(rec, where=f"steps[{i}].")
        by_step: dict[int, tuple[StepRecord, str]] = {}
        for rec in records:
            digest = codec.content_hash(rec)
            seen = by_step.get(rec.step)
            if seen is not None and seen[1] != digest:
                raise Conflict(f"step {rec.step} appears twice in the batch with different "
                               "content", steps=[rec.step])
            by_step[rec.step] = (rec, digest)
        rows = [codec.record_to_row(run_id, rec, d) for rec, d in by_step.values()]
        for attempt in range(WRITE_RETRIES):
            try:
                return self._write_rows(run_id, rows, {s: d for s, (_, d) in by_step.items()},
                                        {s: r for s, (r, _) in by_step.items()})
            except sa.exc.IntegrityError:
                # Only reachable if another writer inserted one of these steps between our
                # check and insert; the retry sees it and answers unchanged or 409.
                if attempt == WRITE_RETRIES - 1:
                    raise
        raise AssertionError("unreachable")

    def _write_rows(self, run_id: str, rows: list[dict[str, Any]],
                    digests: dict[int, str],
                    records: dict[int, StepRecord] | None = None) -> StepBatchResult:
        start_us: int | None = None
        events: list[AlarmEvent] = []
        with self.db.write() as conn:
            run = conn.execute(_RUN_FOR_WRITE, {"b_run_id": run_id}).first()
            if run is None:
                raise NotFound(f"no run {run_id!r}", run_id=run_id)
            last_step = run.last_step
            if not rows:
                return StepBatchResult(written=0, unchanged=0, last_step=last_step)
            lo, hi = min(digests), max(digests)
            # Appending after the run's contiguous end (a cycle's record, the common case):
            # the steps stored from lo on are read once, and they are both the batch's
            # duplicates and every step the new last step may continue into.
            appending = last_step is not None and lo > last_step
            later = conn.execute(_STORED_FROM if appending else _STORED_IN,
                                 {"b_run_id": run_id, "lo": lo, "hi": hi}).all()
            stored = {st: d for st, d in later if st <= hi}
            conflicts = sorted(s for s, d in digests.items() if s in stored and stored[s] != d)
            if conflicts:
                shown = ", ".join(map(str, conflicts[:CONFLICT_STEPS_SHOWN]))
                more = "" if len(conflicts) <= CONFLICT_STEPS_SHOWN else f" (+{len(conflicts) - CONFLICT_STEPS_SHOWN} more)"
                raise Conflict(f"run {run_id!r}: step {shown}{more} already stored with "
                               "different content; nothing was written",
                               steps=conflicts[:CONFLICT_STEPS_SHOWN], run_id=run_id)
            new_rows = [r for r in rows if r["step"] not in stored]
            if new_rows and run.status == RunStatus.finished.value:
                raise Conflict(f"run {run_id!r} is finished; no step is written into it "
                               f"(steps {new_rows[0]['step']}…); nothing was written",
                               field="status", run_id=run_id, status_now=run.status)
            if not new_rows:
                return StepBatchResult(written=0, unchanged=len(rows), last_step=last_step)
            start_us, first = self._time_axis(conn, run_id, new_rows, need_first=not appending,
                                              axis=self._axis_of(conn, run_id))
            horizons = [{"run_id": run_id, "step": r["step"],
                         "eps_tilde_horizon": r["eps_tilde_horizon"],
                         "eps_tilde_horizon_rows": r["eps_tilde_horizon_rows"]}
                        for r in new_rows if r["eps_tilde_horizon"] is not None]
            step_rows = [{k: v for k, v in r.items() if k not in HORIZON_KEYS} for r in new_rows]
            for i in range(0, len(step_rows), INSERT_CHUNK_ROWS):
                conn.execute(steps.insert(), step_rows[i:i + INSERT_CHUNK_ROWS])
            for i in range(0, len(horizons), INSERT_CHUNK_ROWS):
                conn.execute(step_horizons.insert(), horizons[i:i + INSERT_CHUNK_ROWS])
            if appending:
                after: list[int] = sorted({st for st, _ in later} | {r["step"] for r in new_rows})
            else:
                if first is not None and lo < first:
                    last_step = None  # steps before the first one: recount from the start
                after = list(conn.execute(
                    _STEPS_AFTER if last_step is not None else _ALL_STEPS,
                    {"b_run_id": run_id, "after": last_step}).scalars())
            last_step = contiguous_end(after, last_step)
            conn.execute(_SET_LAST_STEP, {"b_run_id": run_id, "b_last_step": last_step,
                                          "b_now_us": _now_us()})
            if self.alarms is not None and records is not None:
                events = self.alarms.on_steps(
                    conn, run_id, [records[r["step"]] for r in sorted(new_rows,
                                                                       key=lambda r: r["step"])])
        self._run_start_us[run_id] = start_us   # committed: the run's time axis is fixed
        if self.alarms is not None:
            self.alarms.publish(events)
        return StepBatchResult(written=len(new_rows), unchanged=len(rows) - len(new_rows),
                               last_step=last_step)

    def _axis_of(self, conn: Connection, run_id: str) -> tuple[int, RunPeriod | None]:
        """The run's year and the period its config states (fixed at creation: kept per run)."""
        axis = self._run_axis.get(run_id)
        if axis is None:
            row = conn.execute(_RUN_AXIS, {"b_run_id": run_id}).one()
            axis = self._run_axis[run_id] = (row.year, run_period(row.config))
        return axis

    def _time_axis(self, conn: Connection, run_id: str, new_rows: list[dict[str, Any]], *,
                   need_first: bool, axis: tuple[int, RunPeriod | None]
                   ) -> tuple[int, int | None]:
        """Check that every step k lies at the run's start + k·T_s, else 409 naming
        ``time_utc``: the start is the period's (a simulated run's config), whose steps are
        0..n_steps−1 (else 409 naming ``step``); without one the first stored step fixes it
        (for a run without steps, the batch's first record), and it must lie within the run's
        year ± 1. Returns the start [µs] and, if asked for or read anyway, the run's first
        stored step.

        Every stored step of a run lies on its axis, so once a run has steps its start never
        changes: it is kept per run after a committed write (runs are never deleted), and an
        append with a known start reads nothing.
        """
        year, period = axis
        start_us = None if need_first else self._run_start_us.get(run_id)
        first = None
        if start_us is None:
            anchor = conn.execute(_FIRST_STEP, {"b_run_id": run_id}).first()
            if anchor is not None:
                first = anchor.step
            if period is not None:
                start_us = codec.to_us(period.start_utc)
            else:
                a_step, a_us = ((anchor.step, anchor.time_utc_us) if anchor is not None
                                else (new_rows[0]["step"], new_rows[0]["time_utc_us"]))
                start_us = a_us - a_step * self.step_us
                lo, hi = (codec.to_us(t) for t in year_window_utc(year))
                if anchor is None and not lo <= start_us < hi:
                    raise Conflict(
                        f"run {run_id!r}: step {a_step} at {_time_text(a_us)} puts the run's "
                        f"step 0 at {_time_text(start_us)}, outside its year {year} ± 1; "
                        "nothing was written", field="time_utc", step=a_step, run_id=run_id)
        if period is not None:
            beyond = [r["step"] for r in new_rows if r["step"] >= period.n_steps]
            if beyond:
                raise Conflict(f"run {run_id!r} has {period.n_steps} steps ({N_STEPS_KEY} in "
                               f"its config), 0..{period.n_steps - 1}; step {beyond[0]} lies "
                               "beyond; nothing was written", field="step", step=beyond[0],
                               run_id=run_id)
        for r in new_rows:
            expected = start_us + r["step"] * self.step_us
            if r["time_utc_us"] != expected:
                raise Conflict(
                    f"run {run_id!r}: step {r['step']} has time_utc "
                    f"{_time_text(r['time_utc_us'])}, but the run's steps lie at its start "
                    f"{_time_text(start_us)} + k·{self.rules.ts_s} s, i.e. "
                    f"{_time_text(expected)}; nothing was written",
                    field="time_utc", step=r["step"], run_id=run_id,
                    expected_time_utc=_time_text(expected))
        return start_us, first

    # ---- steps: reads -----------------------------------------------------------------

    def _require_run(self, conn: Connection, run_id: str) -> None:
        if conn.execute(sa.select(runs.c.run_id).where(runs.c.run_id == run_id)).first() is None:
            raise NotFound(f"no run {run_id!r}", run_id=run_id)

    def read_step_dicts(self, run_id: str, *, start_step: int | None = None,
                        end_step: int | None = None, start_utc: datetime | None = None,
                        end_utc: datetime | None = None,
                        limit: int | None = None) -> list[dict[str, Any]]:
        """Step records as JSON-able dicts, ordered by step, half-open ranges."""
        q = _step_range(_full_steps().where(steps.c.run_id == run_id),
                        start_step, end_step, start_utc, end_utc).order_by(steps.c.step)
        if limit is not None:
            q = q.limit(limit)
        with self.db.read() as conn:
            self._require_run(conn, run_id)
            return [codec.row_to_dict(r) for r in conn.execute(q)]

    def get_step(self, run_id: str, step: int) -> dict[str, Any]:
        """One record as a JSON-able dict, as stored (like :meth:`read_step_dicts`: a record
        stored before a rule that it breaks is read, not a 500)."""
        with self.db.read() as conn:
            self._require_run(conn, run_id)
            row = conn.execute(_full_steps().where(steps.c.run_id == run_id,
                                                   steps.c.step == step)).first()
        if row is None:
            raise NotFound(f"run {run_id!r} has no step {step}", run_id=run_id, step=step)
        return codec.row_to_dict(row)

    def read_raw_columns(self, run_id: str, fields: Sequence[str], *,
                         start_step: int | None = None, end_step: int | None = None,
                         start_utc: datetime | None = None,
                         end_utc: datetime | None = None) -> dict[str, list[Any]]:
        """Stored columns as Python lists (blobs undecoded), ordered by step."""
        names = ["step", *[f for f in fields if f != "step"]]
        cols = [steps.c.time_utc_us if f == "time_utc" else steps.c[f] for f in names]
        q = _step_range(sa.select(*cols).where(steps.c.run_id == run_id),
                        start_step, end_step, start_utc, end_utc).order_by(steps.c.step)
        with self.db.read() as conn:
            self._require_run(conn, run_id)
            result = conn.execute(q).all()
        if not result:
            return {f: [] for f in names}
        return {f: list(col) for f, col in zip(names, zip(*result, strict=True), strict=True)}

    def read_columns(self, run_id: str, fields: Sequence[str], **ranges: Any
                     ) -> dict[str, np.ndarray | list[Any]]:
        """Columns with per-zone lists flattened to ``<field>_<i>`` (1-based).

        Numeric columns are numpy arrays (NaN where a list is missing), others lists.
        """
        unknown = [f for f in fields if f not in codec.COLUMN_FIELDS]
        if unknown:
            raise InvalidInput(f"unknown or non-columnar fields: {', '.join(unknown)}; "
                               f"columnar fields are {', '.join(codec.COLUMN_FIELDS)}",
                               fields=unknown)
        raw = self.read_raw_columns(run_id, list(dict.fromkeys(fields)), **ranges)
        out: dict[str, np.ndarray | list[Any]] = {}
        for name, values in raw.items():
            if name in codec.ARRAY_FIELDS:
                arr, present = codec.decode_array_column(values)
                for i in range(arr.shape[1]):
                    col = arr[:, i].copy()
                    col[~present] = np.nan
                    out[codec.flat_name(name, i)] = col
            elif name == "delivered":
                out.update(codec.flatten_dicts("delivered_", values))
            elif name == "time_utc":
                out[name] = np.asarray(values, dtype=np.int64)
            elif name == "warmup":
                out[name] = np.asarray(values, dtype=bool)
            elif name in ("cost_terms", "degraded", "model_name", "solver", "solver_status"):
                out[name] = values
            elif name in ("step", "dow", "solver_iterations", "model_version"):
                out[name] = values if None in values else np.asarray(values, dtype=np.int64)
            else:
                out[name] = np.asarray([np.nan if v is None else v for v in values], float)
        return out

    # ---- training data ----------------------------------------------------------------

    def _step_arrays(self, run_id: str, start_us: int | None, end_us: int | None) -> StepArrays:
        # Lags need the two steps before the window, the target the step after it.
        pad_us = TRAINING_PAD_STEPS * self.step_us
        raw = self.read_raw_columns(
            run_id,
            ["time_utc", "warmup", "theta_air_degc", "p_dem_kw", "p_server_kw", "tod_h",
             "dow", "residual_prev", "content_hash"],
            start_utc=None if start_us is None else codec.from_us(start_us - pad_us),
            end_utc=None if end_us is None else codec.from_us(end_us + pad_us),
        )
        p_server, _ = codec.decode_array_column(raw["p_server_kw"])
        residual, has_res = codec.decode_array_column(raw["residual_prev"])
        return StepArrays(
            step=np.asarray(raw["step"], dtype=np.int64),
            time_utc_us=np.asarray(raw["time_utc"], dtype=np.int64),
            warmup=np.asarray(raw["warmup"], dtype=bool),
            theta_air_degc=np.asarray(raw["theta_air_degc"], float),
            p_dem_kw=np.asarray(raw["p_dem_kw"], float),
            p_server_kw=p_server if p_server.size else np.empty((len(raw["step"]), 0)),
            tod_h=np.asarray(raw["tod_h"], float),
            dow=np.asarray(raw["dow"], float),
            residual_prev=residual,
            has_residual=has_res & ~np.isnan(residual).any(axis=1) if residual.size else has_res,
            content_hash=np.asarray(raw["content_hash"], dtype=object),
        )

    def training_data(self, query: TrainingQuery) -> TrainingData:
        """Features and targets ε(j) for several selections (see ``training`` module)."""
        timezone = query.timezone or self.default_timezone
        if timezone not in _known_timezones():   # never a path from a request: a known key
            raise InvalidInput(f"unknown timezone {timezone!r}: an IANA time zone, e.g. "
                               f"{self.default_timezone}", field="timezone")
        seen: set[tuple[str, int]] = set()
        parts: list[dict[str, list[Any]]] = []
        counts: list[int] = []
        digest = hashlib.sha256()
        for sel in query.selections:
            start, end = sel.start_utc, sel.end_utc
            if sel.last_months is not None:
                as_of = query.as_of_utc or sel.end_utc
                if as_of is None:
                    raise InvalidInput("a selection with last_months needs as_of_utc in the "
                                       "query or an end_utc", run_id=sel.run_id)
                window_start = months_before(as_of, sel.last_months, timezone)
                if window_start < TIME_MIN_UTC:
                    raise InvalidInput(
                        f"selection of run {sel.run_id!r}: {sel.last_months} months before "
                        f"{as_of.isoformat()} is {window_start.isoformat()}, before the "
                        f"earliest time the API takes ({TIME_MIN_UTC.isoformat()})",
                        field="selections.last_months", run_id=sel.run_id)
                start = window_start if start is None else max(start, window_start)
                end = as_of if end is None else min(end, as_of)
            start_us = None if start is None else codec.to_us(start)
            end_us = None if end is None else codec.to_us(end)
            rows = training_rows(self._step_arrays(sel.run_id, start_us, end_us),
                                 start_us, end_us)
            fresh = [i for i, s in enumerate(rows.step.tolist()) if (sel.run_id, s) not in seen]
            seen.update((sel.run_id, int(s)) for s in rows.step[fresh])
            counts.append(len(fresh))
            if not fresh:
                continue
            idx = np.asarray(fresh, dtype=np.int64)
            part: dict[str, list[Any]] = {
                "run_id": [sel.run_id] * len(fresh),
                "step": rows.step[idx].tolist(),
                "time_utc": codec.iso_utc_many(rows.time_utc_us[idx]),
            }
            for name, col in rows.features.items():
                part[name] = col[idx].tolist()
            for i in range(rows.eps.shape[1]):
                part[f"eps_{i + 1}"] = rows.eps[idx, i].tolist()
            for i in fresh:
                digest.update(rows.hashes[i].encode())
            parts.append(part)
        columns = _concat_parts(parts)
        n_rows = len(columns.get("step", []))
        return TrainingData(n_rows=n_rows, columns=columns, selection_rows=counts,
                            fingerprint=digest.hexdigest() if n_rows else "")


def _concat_parts(parts: list[dict[str, list[Any]]]) -> dict[str, list[Any]]:
    if not parts:
        base = ["run_id", "step", "time_utc", *BUILDING_FEATURES]
        return {k: [] for k in dict.fromkeys(base)}
    keys = list(dict.fromkeys(k for p in parts for k in p))
    shapes = {tuple(p) for p in parts}
    if len(shapes) > 1:
        raise InvalidInput("the selected runs differ in their number of zones or server "
                           f"loads; columns: {sorted(set(keys))}")
    return {k: [v for p in parts for v in p[k]] for k in keys}


__all__ = ["Store", "contiguous_end"]
