"""The datastore service (DESIGN §7): runs, per-step records, columns, training data.

``create_app(settings)`` builds the engines and runs ``alembic upgrade head`` in its
lifespan; nothing happens at import time. Run it with ``ems serve datastore`` or
``uvicorn --factory services.datastore.app:create_app``.
"""

from __future__ import annotations

import io
import json
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from datetime import datetime
from typing import Annotated, Any, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pydantic_core
import sqlalchemy as sa
from fastapi import APIRouter, FastAPI, Path, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from services.datastore import codec
from services.datastore.alarms import AlarmBook, AlarmWebhook, alarms_router
from services.datastore.audit import audit_router
from services.datastore.db import Database
from services.datastore.request_audit import DatabaseDelivery, request_audit_router
from services.datastore.rules import RecordRules
from services.datastore.settings import DatastoreSettings
from services.datastore.store import Store
from services.datastore.trends import trends_router
from shared.audit_trail import name_resource
from shared.auth import Requires, Scope
from shared.building import Building, load_building
from shared.errors import ErrorCode, InvalidInput
from shared.schemas.base import AwareDatetime
from shared.schemas.datastore import (
    Run,
    RunCreate,
    RunStatus,
    RunStatusInfo,
    RunUpdate,
    StepBatch,
    StepBatchResult,
    StepColumns,
    StepRecord,
    TrainingData,
    TrainingQuery,
)
from shared.service import (
    COMPUTES,
    create_service_app,
    json_response,
    problem_response,
    problem_responses,
)

log = logging.getLogger("resems.datastore")

INLINE_PARSE_BYTES = 64 * 1024
"""Step batches up to this size are parsed on the event loop, bigger ones in the thread pool."""
PARQUET_MEDIA_TYPE = "application/vnd.apache.parquet"
RUN_ID = Annotated[str, Path(pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="run id")]
StepQuery = Annotated[int | None, Query(ge=-100_000, le=10_000_000)]

DESCRIPTION = """The system of record: runs and one record per control step.

* Step writes are batches, all or nothing and idempotent: a step stored again with the same
  content is a no-op (counted as `unchanged`), with different content a 409 naming the step.
* Ranges are half-open: `start_step ≤ step < end_step`, `start_utc ≤ time_utc < end_utc`.
* The request audit trail (`/audit/requests`): every state-changing request of every
  service — who, which route and resource, when, the status; appended with scope `audit`,
  read with `admin`.
* Alarms (`/alarms`): raised and cleared as steps and trend samples are stored, under the
  building description's `alarms` rules; acknowledged with scope `operate`.
* The trend log (`/trends`): every field point a gateway polls, sampled at an interval,
  with its quality; read raw or in buckets (min/mean/max, worst quality), or as CSV.
* Columnar reads flatten per-zone lists to `<field>_<i>` (i 1-based, zone order of the
  building description), e.g. `theta_degc_1..theta_degc_9`, `residual_prev_1..9`.
"""


def _step_batch_schema(rules: RecordRules) -> dict[str, Any]:
    """StepBatch with the building's bounds on every record (what ``RecordRules`` checks)."""
    schema = StepBatch.model_json_schema(ref_template="#/components/schemas/{model}")
    schema.pop("$defs", None)
    record = StepRecord.model_json_schema(ref_template="#/components/schemas/{model}")
    schema["properties"]["steps"]["items"] = rules.record_json_schema(record)
    return schema


# One field name of GET …/columns, and a comma-separated list of them (blank: all).
_FIELD = "(?:" + "|".join(codec.COLUMN_FIELDS) + ")"
FIELDS_PATTERN = rf"^(?:\s*{_FIELD}\s*(?:,\s*{_FIELD}\s*)*)?$"


def _store(request: Request) -> Store:
    return request.app.state.store


def _json(content: Any, status_code: int = 200) -> Response:
    # pydantic-core's serializer: several times faster than json for long float lists
    return Response(pydantic_core.to_json(content), status_code=status_code,
                    media_type="application/json")


def _parse_fields(fields: str | None) -> list[str]:
    if fields is None or not fields.strip():
        return [f for f in codec.COLUMN_FIELDS if f != "step"]
    names = [f.strip() for f in fields.split(",") if f.strip()]
    unknown = [f for f in names if f not in codec.COLUMN_FIELDS]
    if unknown:
        raise InvalidInput(f"unknown or non-columnar fields: {', '.join(unknown)}; columnar "
                           f"fields are {', '.join(codec.COLUMN_FIELDS)}", fields=unknown)
    return names


def _check_range(start_step: int | None, end_step: int | None,
                 start_utc: datetime | None, end_utc: datetime | None) -> None:
    if start_step is not None and end_step is not None and end_step < start_step:
        raise InvalidInput("end_step must not be before start_step")
    if start_utc is not None and end_utc is not None and end_utc < start_utc:
        raise InvalidInput("end_utc must not be before start_utc")


def _json_column(name: str, col: Any) -> list[Any]:
    if name == "time_utc":
        return codec.iso_utc_many(col)
    if isinstance(col, np.ndarray) and col.dtype.kind == "f":
        values = col.tolist()
        nan = np.isnan(col)
        if nan.any():  # JSON has no NaN: a missing value is null
            for i in np.flatnonzero(nan).tolist():
                values[i] = None
        return values
    return col.tolist() if isinstance(col, np.ndarray) else list(col)


def _arrow_column(name: str, col: Any) -> pa.Array:
    if name == "time_utc":
        return pa.array(np.asarray(col, dtype=np.int64)).cast(pa.timestamp("us", tz="UTC"))
    if name == "cost_terms":  # free-form keys: a JSON text per step
        return pa.array([json.dumps(v, sort_keys=True) for v in col], type=pa.string())
    if name == "degraded":
        return pa.array(col, type=pa.list_(pa.string()))
    if isinstance(col, np.ndarray) and col.dtype.kind == "f":
        return pa.array(col, mask=np.isnan(col), type=pa.float64())
    return pa.array(col)


def _router(rules: RecordRules) -> APIRouter:
    r = APIRouter(tags=["datastore"])

    @r.post("/runs", dependencies=[Requires(Scope.CONTROL)], response_model=Run, status_code=201, summary="create a run",
            description="Creates a run (201). The same `run_id` with the same content again "
            "answers 200 with the stored run; with different content 409.",
            responses={200: {"model": Run, "description": "the run existed already"},
                       **problem_responses(409)})
    def create_run(body: RunCreate, request: Request, response: Response) -> Run:
        run, created = _store(request).create_run(body)
        name_resource(request, run_id=run.run_id)
        response.status_code = status.HTTP_201_CREATED if created else status.HTTP_200_OK
        return run

    @r.get("/runs", dependencies=[Requires(Scope.READ)], response_model=list[Run], summary="list runs",
           description="All runs, oldest first, optionally filtered.")
    def list_runs(request: Request,
                  scenario: Annotated[str | None, Query(max_length=16)] = None,
                  year: Annotated[int | None, Query(ge=1990, le=2100)] = None,
                  status: RunStatus | None = None) -> list[Run]:
        return _store(request).list_runs(scenario=scenario, year=year, status=status)

    @r.get("/runs/{run_id}", dependencies=[Requires(Scope.READ)], response_model=Run, summary="one run")
    def get_run(run_id: RUN_ID, request: Request) -> Run:
        return _store(request).get_run(run_id)

    @r.patch("/runs/{run_id}", dependencies=[Requires(Scope.CONTROL)], response_model=Run, summary="update status or configuration",
             description="Sets the fields given (status, config); the creation content that "
             "`POST /runs` compares against stays as created. The status only moves forward: "
             "created → running → finished | failed, and failed → running (a resume); setting "
             "the status a run has is a no-op. A finished run is final (its config too). "
             "Anything else is refused with 409 naming the field, and nothing changes.",
             responses=problem_responses(409))
    def update_run(run_id: RUN_ID, body: RunUpdate, request: Request) -> Run:
        return _store(request).update_run(run_id, body)

    @r.get("/runs/{run_id}/status", dependencies=[Requires(Scope.READ)], response_model=RunStatusInfo,
           summary="status and last completed step",
           description="What the orchestrator resumes from: continue at `last_step + 1`.")
    def run_status(run_id: RUN_ID, request: Request) -> RunStatusInfo:
        return _store(request).run_status(run_id)

    @r.post("/runs/{run_id}/steps", dependencies=[Requires(Scope.CONTROL)], response_model=StepBatchResult,
            summary="write a batch of step records",
            description="Body: `StepBatch`. All or nothing. A step already stored with the same "
            "content is a no-op (`unchanged`); with different content the whole batch is "
            "refused with 409 naming the steps (`steps` in the problem details). Updates the "
            "run's `last_step` (end of the contiguous steps from the first stored one).\n\n"
            "Refused with nothing written: a value outside the building's bounds or a list "
            "without the building's zone count (422 naming the field, e.g. "
            "`steps[3].theta_degc[8]`); a new step into a finished run, or a `time_utc` other "
            "than the run's start + step·T_s — the first stored step (or the batch's first "
            "record) fixes the start — (409 naming `status` or `time_utc`).",
            responses=problem_responses(409),
            openapi_extra={"requestBody": {"required": True, "content": {
                "application/json": {"schema": _step_batch_schema(rules)}}}})
    async def write_steps(run_id: RUN_ID, request: Request) -> Response:
        # Parsed by pydantic-core straight from the bytes: a year of records with their
        # horizons is tens of MB, and json.loads first would double the parse time.
        raw = await request.body()
        try:
            # A cycle's one record (a few kB) is parsed on the event loop: a thread-pool hop
            # costs more CPU than its parse (issue 13); big batches go to the pool.
            batch = (StepBatch.model_validate_json(raw) if len(raw) <= INLINE_PARSE_BYTES
                     else await run_in_threadpool(StepBatch.model_validate_json, raw))
        except ValidationError as exc:
            raise RequestValidationError(
                [{**e, "loc": ("body", *e["loc"])} for e in exc.errors(include_url=False)]
            ) from exc
        return json_response(
            await run_in_threadpool(_store(request).write_steps, run_id, batch.steps))

    @r.get("/runs/{run_id}/steps", dependencies=[Requires(Scope.READ)], response_model=list[StepRecord],
           summary="read step records by step or time range",
           description="Half-open ranges; ordered by step; at most `limit` records (page on "
           "with `start_step` = last step + 1).")
    def read_steps(run_id: RUN_ID, request: Request,
                   start_step: StepQuery = None, end_step: StepQuery = None,
                   start_utc: Annotated[AwareDatetime | None, Query()] = None,
                   end_utc: Annotated[AwareDatetime | None, Query()] = None,
                   limit: Annotated[int | None, Query(ge=1, le=20_000)] = None) -> Response:
        _check_range(start_step, end_step, start_utc, end_utc)
        store = _store(request)
        page = min(limit or store_settings(request).read_page_steps, 20_000)
        return _json(store.read_step_dicts(run_id, start_step=start_step, end_step=end_step,
                                           start_utc=start_utc, end_utc=end_utc, limit=page))

    @r.get("/runs/{run_id}/steps/{step}", dependencies=[Requires(Scope.READ)], response_model=StepRecord, summary="one step record",
           description="404 for an unknown run or a step not stored.")
    def get_step(run_id: RUN_ID, step: Annotated[int, Path(ge=-100_000, le=10_000_000)],
                 request: Request) -> Response:
        return _json(_store(request).get_step(run_id, step))

    @r.get("/runs/{run_id}/columns", dependencies=[Requires(Scope.READ)], response_model=StepColumns,
           summary="read steps as columns (JSON or Parquet)",
           description="`fields` is a comma-separated list of "
           f"{', '.join(codec.COLUMN_FIELDS)} (default: all); `step` is always included. "
           "Per-zone lists are flattened to `<field>_<i>` (1-based), a missing list gives "
           "null. `format=parquet` answers an Apache Parquet file with the same columns "
           "(`time_utc` as timestamp[us, UTC], `cost_terms` as JSON text).",
           responses={200: {"content": {PARQUET_MEDIA_TYPE: {}}}})
    def read_columns(run_id: RUN_ID, request: Request,
                     fields: Annotated[str | None, Query(max_length=2000,
                                                         pattern=FIELDS_PATTERN)] = None,
                     start_step: StepQuery = None, end_step: StepQuery = None,
                     start_utc: Annotated[AwareDatetime | None, Query()] = None,
                     end_utc: Annotated[AwareDatetime | None, Query()] = None,
                     format: Literal["json", "parquet"] = "json") -> Response:
        _check_range(start_step, end_step, start_utc, end_utc)
        cols = _store(request).read_columns(
            run_id, _parse_fields(fields), start_step=start_step, end_step=end_step,
            start_utc=start_utc, end_utc=end_utc)
        if format == "parquet":
            table = pa.table({k: _arrow_column(k, v) for k, v in cols.items()})
            buf = io.BytesIO()
            pq.write_table(table, buf)
            return Response(buf.getvalue(), media_type=PARQUET_MEDIA_TYPE)
        body = {k: _json_column(k, v) for k, v in cols.items()}
        return _json({"run_id": run_id, "n_rows": len(body["step"]), "columns": body})

    @r.post("/training-data", dependencies=[Requires(Scope.READ)], openapi_extra=COMPUTES, response_model=TrainingData,
            summary="residuals and features for several runs and windows",
            responses=problem_responses(404),
            description="One row per usable step j: the features at j (built with "
            "`shared.features.feature_columns`) and `eps_<i>` = ε_i(j), the residual_prev "
            "of step j+1. Warm-up steps and steps without a target are left out.")
    def training_data(body: TrainingQuery, request: Request) -> Response:
        data = _store(request).training_data(body)
        return _json(data.model_dump(mode="json"))

    return r


def store_settings(request: Request) -> DatastoreSettings:
    return request.app.state.settings


@dataclass(frozen=True)
class DatastorePorts:
    """What the datastore is wired with: the building whose records it keeps (their bounds,
    the step and the time zone). The database itself is opened at start-up from the
    settings' URL and closed at shutdown."""

    building: Building

    @classmethod
    def from_settings(cls, settings: DatastoreSettings) -> DatastorePorts:
        return cls(building=load_building(settings.building_file))


def create_app(settings: DatastoreSettings | None = None, *,
               ports: DatastorePorts | None = None) -> FastAPI:
    """The datastore app: settings in, ports built (or given), app returned."""
    settings = settings or DatastoreSettings()
    building = (ports or DatastorePorts.from_settings(settings)).building
    rules = RecordRules.from_building(building)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        db = await run_in_threadpool(Database, settings)
        app.state.db = db
        webhook = (AlarmWebhook(settings.alarm_webhook_url)
                   if settings.alarm_webhook_url else None)
        app.state.alarm_webhook = webhook
        app.state.alarms = AlarmBook(building, notify=webhook)
        app.state.store = Store(db, default_timezone=building.site.timezone, rules=rules,
                                alarms=app.state.alarms)
        try:
            yield
        finally:
            if webhook is not None:
                await run_in_threadpool(webhook.close)
            db.dispose()

    async def ready(app: FastAPI) -> dict[str, bool]:
        db = getattr(app.state, "db", None)
        return {"database": db is not None and await run_in_threadpool(db.ping)}

    app = create_service_app(service="datastore", settings=settings, description=DESCRIPTION,
                             lifespan=lifespan, ready_check=ready, dependency_unavailable=True,
                             audit_deliver=DatabaseDelivery(
                                 lambda: getattr(app.state, "db", None)))

    @app.exception_handler(sa.exc.OperationalError)
    async def _database_down(request: Request, exc: sa.exc.OperationalError) -> Response:
        # The database is unreachable or busy beyond its timeout: the request may be retried.
        log.warning("database error on %s: %s", request.url.path, exc)
        return problem_response(503, "unavailable", "the database is unreachable or busy; "
                                "retry", code=ErrorCode.UNAVAILABLE.value,
                                instance=str(request.url.path))

    app.include_router(_router(rules))
    app.include_router(audit_router())
    app.include_router(request_audit_router())
    app.include_router(trends_router(settings.trend_csv_max_days))
    app.include_router(alarms_router())
    return app
