"""Typed client of the datastore service (DESIGN §7): runs, step records, columns, training."""

from __future__ import annotations

import io
from collections.abc import Sequence
from datetime import datetime
from typing import TYPE_CHECKING, Any

from pydantic import TypeAdapter

from shared.clients.base import ServiceClient
from shared.errors import NotFound
from shared.schemas.alarms import Alarm
from shared.schemas.audit import AuditBatch, AuditRecord, AuditWriteResult
from shared.schemas.datastore import (
    Run,
    RunCreate,
    RunStatus,
    RunStatusInfo,
    RunUpdate,
    StepBatchResult,
    StepColumns,
    StepRecord,
    TrainingData,
    TrainingQuery,
)
from shared.schemas.request_audit import (
    RequestAuditBatch,
    RequestAuditPage,
    RequestAuditRecord,
    RequestAuditWriteResult,
)
from shared.schemas.trends import TrendBatch, TrendSample, TrendSeries, TrendWriteResult

if TYPE_CHECKING:
    import pandas as pd

DEFAULT_BATCH_BYTES = 4 * 1024 * 1024  # below the services' default 8 MiB body limit
READ_PAGE_STEPS = 5_000

_RUNS = TypeAdapter(list[Run])
_STEPS = TypeAdapter(list[StepRecord])
_AUDIT = TypeAdapter(list[AuditRecord])


def _ranges(start_step: int | None, end_step: int | None, start_utc: datetime | None,
            end_utc: datetime | None) -> dict[str, Any]:
    params: dict[str, Any] = {}
    if start_step is not None:
        params["start_step"] = start_step
    if end_step is not None:
        params["end_step"] = end_step
    if start_utc is not None:
        params["start_utc"] = start_utc.isoformat()
    if end_utc is not None:
        params["end_utc"] = end_utc.isoformat()
    return params


class DatastoreClient(ServiceClient):
    """Ranges are half-open everywhere: ``start_step ≤ step < end_step``, same for times."""

    service = "datastore"

    # ---- runs -------------------------------------------------------------------------

    def create_run(self, body: RunCreate) -> Run:
        """Create a run; the same run_id with the same content returns the stored run."""
        return self.send_model("POST", "/runs", body, Run)

    def get_run(self, run_id: str) -> Run:
        return self.get_model(f"/runs/{run_id}", Run)

    def list_runs(self, scenario: str | None = None, year: int | None = None,
                  status: RunStatus | None = None) -> list[Run]:
        params = {k: v for k, v in {"scenario": scenario, "year": year,
                                    "status": None if status is None else str(status)}.items()
                  if v is not None}
        return _RUNS.validate_python(self.request("GET", "/runs", params=params).json())

    def update_run(self, run_id: str, body: RunUpdate) -> Run:
        return self.send_model("PATCH", f"/runs/{run_id}", body, Run)

    def run_status(self, run_id: str) -> RunStatusInfo:
        """Status and last completed step: resume at ``last_step + 1``."""
        return self.get_model(f"/runs/{run_id}/status", RunStatusInfo)

    # ---- steps ------------------------------------------------------------------------

    def write_steps(self, run_id: str, records: Sequence[StepRecord], *,
                    max_batch_bytes: int = DEFAULT_BATCH_BYTES) -> StepBatchResult:
        """Write records; idempotent (a retry of the same records answers ``unchanged``).

        Records are sent in batches of at most ``max_batch_bytes`` of JSON, in order. Each
        batch is all or nothing; if a later batch fails (e.g. 409), earlier ones stay
        written — send one batch (fewer records) where all-or-nothing over the whole call
        matters.
        """
        written = unchanged = 0
        last_step: int | None = None
        chunk: list[str] = []
        size = 0

        def flush() -> None:
            nonlocal written, unchanged, last_step, chunk, size
            body = '{"steps":[' + ",".join(chunk) + "]}"
            res = StepBatchResult.model_validate_json(self.request(
                "POST", f"/runs/{run_id}/steps", content=body, idempotent=True,
                headers={"Content-Type": "application/json"}).content)
            written += res.written
            unchanged += res.unchanged
            last_step = res.last_step
            chunk, size = [], 0

        for rec in records:
            text = rec.model_dump_json()
            if chunk and size + len(text) + 16 > max_batch_bytes:
                flush()
            chunk.append(text)
            size += len(text) + 1
        if chunk or not records:
            flush()
        return StepBatchResult(written=written, unchanged=unchanged, last_step=last_step)

    def get_step(self, run_id: str, step: int) -> StepRecord | None:
        """One record; None if the run exists but has no such step (unknown run: NotFound)."""
        try:
            return self.get_model(f"/runs/{run_id}/steps/{step}", StepRecord)
        except NotFound as err:
            if "step" in err.extra:
                return None
            raise

    def read_steps(self, run_id: str, start_step: int | None = None,
                   end_step: int | None = None, *, start_utc: datetime | None = None,
                   end_utc: datetime | None = None,
                   page_steps: int = READ_PAGE_STEPS) -> list[StepRecord]:
        """Records ordered by step (pages through long ranges)."""
        out: list[StepRecord] = []
        params = _ranges(start_step, end_step, start_utc, end_utc)
        while True:
            page = _STEPS.validate_python(self.request(
                "GET", f"/runs/{run_id}/steps", params={**params, "limit": page_steps}).json())
            out.extend(page)
            if len(page) < page_steps:
                return out
            params["start_step"] = page[-1].step + 1

    def _column_params(self, fields: Sequence[str] | None, fmt: str,
                       ranges: dict[str, Any]) -> dict[str, Any]:
        params = {**ranges, "format": fmt}
        if fields:
            params["fields"] = ",".join(fields)
        return params

    def read_columns(self, run_id: str, fields: Sequence[str] | None = None,
                     start_step: int | None = None, end_step: int | None = None, *,
                     start_utc: datetime | None = None,
                     end_utc: datetime | None = None) -> dict[str, list[Any]]:
        """Columns ``{name: values}``; always holds ``step``. Per-zone lists are flattened to
        ``<field>_<i>`` (1-based), e.g. ``theta_degc_1``; a missing list gives None."""
        params = self._column_params(fields, "json",
                                     _ranges(start_step, end_step, start_utc, end_utc))
        resp = self.request("GET", f"/runs/{run_id}/columns", params=params)
        return StepColumns.model_validate(resp.json()).columns

    def read_columns_frame(self, run_id: str, fields: Sequence[str] | None = None,
                           start_step: int | None = None, end_step: int | None = None, *,
                           start_utc: datetime | None = None,
                           end_utc: datetime | None = None) -> pd.DataFrame:
        """The same columns as a DataFrame (fetched as Parquet); ``time_utc`` is tz-aware,
        missing per-zone values are NaN, ``cost_terms`` is JSON text."""
        import pyarrow.parquet as pq

        params = self._column_params(fields, "parquet",
                                     _ranges(start_step, end_step, start_utc, end_utc))
        resp = self.request("GET", f"/runs/{run_id}/columns", params=params)
        return pq.read_table(io.BytesIO(resp.content)).to_pandas()

    # ---- training ---------------------------------------------------------------------

    def training_data(self, query: TrainingQuery) -> TrainingData:
        """Features and targets ε(j) for several (run, window) selections in one call."""
        return self.send_model("POST", "/training-data", query, TrainingData, idempotent=True)

    # ---- the gateway audit trail ---------------------------------------------------------

    def write_audit(self, records: Sequence[AuditRecord]) -> AuditWriteResult:
        """Append gateway audit records (idempotent per entry_id)."""
        return self.send_model("POST", "/audit", AuditBatch(records=list(records)),
                               AuditWriteResult, idempotent=True)

    def read_audit(self, gateway: str | None = None, point: str | None = None,
                   action: str | None = None, start_utc: datetime | None = None,
                   end_utc: datetime | None = None, limit: int = 1000) -> list[AuditRecord]:
        """Audit records in time order, ``start_utc ≤ time_utc < end_utc``."""
        params: dict[str, Any] = {k: v for k, v in {"gateway": gateway, "point": point,
                                                     "action": action}.items() if v is not None}
        params |= _ranges(None, None, start_utc, end_utc)
        params["limit"] = limit
        return _AUDIT.validate_python(self.request("GET", "/audit", params=params).json())

    # ---- the request audit trail (issue 28 item 6) ----------------------------------------

    def write_request_audit(self, records: Sequence[RequestAuditRecord]
                            ) -> RequestAuditWriteResult:
        """Append request audit records (idempotent per record_id; scope ``audit``)."""
        return self.send_model("POST", "/audit/requests",
                               RequestAuditBatch(records=list(records)),
                               RequestAuditWriteResult, idempotent=True)

    def read_request_audit(self, *, cursor: str | None = None, limit: int = 1000,
                           start_utc: datetime | None = None, end_utc: datetime | None = None,
                           **filters: str) -> RequestAuditPage:
        """One page of request audit records in time order (scope ``admin``); ``filters``:
        service, principal, method, route, resource, outcome (``409``, ``4xx``)."""
        params: dict[str, Any] = {k: v for k, v in filters.items() if v is not None}
        params |= _ranges(None, None, start_utc, end_utc)
        params["limit"] = limit
        if cursor is not None:
            params["cursor"] = cursor
        return RequestAuditPage.model_validate_json(
            self.request("GET", "/audit/requests", params=params).content)

    # ---- the trend log (issue 29 item 7) ---------------------------------------------------

    def write_trends(self, samples: Sequence[TrendSample]) -> TrendWriteResult:
        """Append trend samples (idempotent per gateway, point and time; scope ``control``)."""
        return self.send_model("POST", "/trends", TrendBatch(samples=list(samples)),
                               TrendWriteResult, idempotent=True)

    def _trend_params(self, point: str, start: datetime, end: datetime,
                      gateway: str | None) -> dict[str, Any]:
        params: dict[str, Any] = {"point": point, "start": start.isoformat(),
                                  "end": end.isoformat()}
        if gateway is not None:
            params["gateway"] = gateway
        return params

    def read_trend(self, point: str, start: datetime, end: datetime, *,
                   gateway: str | None = None, max_points: int | None = None) -> TrendSeries:
        """One point's samples in ``start ≤ time < end``: raw, or bucketed beyond
        ``max_points`` (the datastore's default 1000)."""
        params = self._trend_params(point, start, end, gateway)
        if max_points is not None:
            params["max_points"] = max_points
        return TrendSeries.model_validate_json(
            self.request("GET", "/trends", params=params).content)

    def read_trend_csv(self, point: str, start: datetime, end: datetime, *,
                       gateway: str | None = None) -> str:
        """The raw samples as CSV text (header ``gateway,point,time_utc,value,quality,
        read_utc``)."""
        return self.request("GET", "/trends.csv",
                            params=self._trend_params(point, start, end, gateway)).text

    # ---- alarms (issue 30 item 1) ----------------------------------------------------------

    def list_alarms(self, *, active: bool | None = None, run_id: str | None = None,
                    since: datetime | None = None, limit: int | None = None) -> list[Alarm]:
        """Alarms newest first (scope ``read``); ``since``: those active at or after it."""
        params: dict[str, Any] = {}
        if active is not None:
            params["active"] = "true" if active else "false"
        if run_id is not None:
            params["run_id"] = run_id
        if since is not None:
            params["since"] = since.isoformat()
        if limit is not None:
            params["limit"] = limit
        return _ALARMS.validate_json(self.request("GET", "/alarms", params=params).content)

    def ack_alarm(self, alarm_id: int) -> Alarm:
        """Acknowledge an alarm (scope ``operate``): the answer names who and when."""
        return self.send_model("POST", f"/alarms/{int(alarm_id)}/ack", None, Alarm,
                               idempotent=True)


_ALARMS = TypeAdapter(list[Alarm])

__all__ = ["DatastoreClient"]
