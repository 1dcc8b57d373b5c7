"""The ui service (issue 16): the operator's page and the JSON API it reads.

``create_app(settings)`` wires the typed clients of the other services in its lifespan;
nothing is built at import time. Run it with ``ems serve ui`` (port 8707) or as part of
``ems up``. Read-only: the page never writes to a service. The one state-changing request,
``POST /api/session`` (the login), is checked by the shared bearer-token guard.

Auth (``EMS_API_TOKEN`` set): the page and its static files load without it; every
``/api/…`` read needs the session cookie the login sets (an HMAC of the token and the
cookie's expiry, never the token itself) or the bearer token as an ``Authorization`` header.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import importlib
import json
import logging
import secrets
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path as FilePath
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles

from services.ui import UPLOT_VERSION
from services.ui.settings import UiSettings
from services.ui.views import HISTORY_GROUPS, STUDY_FILE, STUDY_NAME, UiBackend, UiPorts
from shared.building import load_building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.gateway import GatewayClient
from shared.clients.twin import TwinClient
from shared.errors import EmsError, ErrorCode, InvalidInput
from shared.schemas.base import AwareDatetime
from shared.service import create_service_app, problem_responses

log = logging.getLogger("resems.ui")

SESSION_COOKIE = "ems_ui_session"
SESSION_CONTEXT = b"resems-ui-session|"
RUN_ID = Annotated[str, Query(pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="run id")]
StudyName = Annotated[str, Path(pattern=STUDY_NAME.pattern,
                                description="a directory of <data dir>/reports")]
StudyFile = Annotated[str, Path(pattern=STUDY_FILE.pattern,
                                description="a figure, CSV, markdown or JSON file of it")]
HistoryGroup = Literal["temperatures", "inputs", "residuals"]
"""The history view's signal groups (``views.HISTORY_GROUPS``)."""
SSE_HEARTBEAT_S = 15.0
"""A comment line this often keeps proxies from closing an idle event stream [s]."""

DESCRIPTION = """The operator's page of resEMS: the building now, the plan, the history, the
models and the studies, read from the other services' REST APIs (and the study reports in
the data directory). Read-only.

* `/` — the page; `/static/…` its scripts, styles and the vendored uPlot (MIT).
* `/api/…` — what the page reads (JSON); `/api/events` — server-sent events when a run
  records a new step.
* `POST /api/session` with the bearer token — a session cookie for the page's reads.
"""


# --- auth ---------------------------------------------------------------------------------

def session_value(token: str, expires_s: int) -> str:
    """``<expiry>.<HMAC-SHA256(token, context|expiry)>``: proves the token without holding it."""
    mac = hmac.new(token.encode(), SESSION_CONTEXT + str(expires_s).encode(), hashlib.sha256)
    return f"{expires_s}.{mac.hexdigest()}"


def session_valid(token: str, value: str, now_s: float) -> bool:
    expiry, _, _mac = value.partition(".")
    if not expiry.isdigit() or int(expiry) < now_s:
        return False
    return secrets.compare_digest(value.encode(), session_value(token, int(expiry)).encode())


def _require_reader(request: Request) -> None:
    """A read of ``/api/…``: the session cookie or the bearer token, when a token is set."""
    token = request.app.state.settings.api_token
    if not token:
        return
    given = request.headers.get("authorization", "")
    if secrets.compare_digest(given.encode(), f"Bearer {token}".encode()):
        return
    cookie = request.cookies.get(SESSION_COOKIE)
    if cookie and session_valid(token, cookie, time.time()):
        return
    raise EmsError("this page's data needs a login (POST /api/session with the API "
                   "bearer token) or the bearer token", code=ErrorCode.UNAUTHORIZED)


Reader = Depends(_require_reader)


def _backend(request: Request) -> UiBackend:
    return request.app.state.backend


Backend = Annotated[UiBackend, Depends(_backend)]


def _ports(settings: UiSettings) -> UiPorts:
    kw: dict[str, Any] = {"token": settings.api_token, "timeout_s": settings.http_timeout_s,
                          "tls": settings.client_tls()}
    gateway: TwinClient = (GatewayClient(settings.gateway_url, **kw) if settings.gateway_url
                           else TwinClient(settings.twin_url, **kw))
    return UiPorts(datastore=DatastoreClient(settings.datastore_url, **kw),
                     estimator=EstimatorClient(settings.estimator_url, **kw),
                     controller=ControllerClient(settings.controller_url, **kw),
                     gateway=gateway)


def _static_dir() -> FilePath:
    return FilePath(str(resources.files("services.ui") / "static"))


# --- routes ---------------------------------------------------------------------------------

def _api(settings: UiSettings) -> APIRouter:
    r = APIRouter(prefix="/api", tags=["ui"])

    @r.get("/session", summary="is a login needed, and is there one",
           response_model=dict[str, Any])
    def get_session(request: Request) -> dict[str, Any]:
        token = settings.api_token
        cookie = request.cookies.get(SESSION_COOKIE)
        return {"auth_required": bool(token),
                "authenticated": not token or bool(cookie and session_valid(
                    token, cookie, time.time()))}

    @r.post("/session", status_code=204, summary="log in: a session cookie for the page",
            description="Needs the API token as a bearer header (the shared guard checks it; "
            "a wrong one is 401). Sets an HttpOnly, SameSite=Strict cookie valid for "
            "EMS_UI_SESSION_HOURS. Body: none or `{}`.")
    def login(response: Response) -> Response:
        response = Response(status_code=204)
        if settings.api_token:
            max_age = int(settings.ui_session_hours * 3600)
            value = session_value(settings.api_token, int(time.time()) + max_age)
            response.set_cookie(SESSION_COOKIE, value, max_age=max_age, httponly=True,
                                samesite="strict", secure=settings.cookie_secure, path="/")
        return response

    @r.get("/overview", dependencies=[Reader], response_model=dict[str, Any],
           summary="the building, the services' readiness and the runs",
           responses=problem_responses(401))
    def overview(ui: Backend) -> dict[str, Any]:
        return {"building": ui.building(), "services": ui.services(), "runs": ui.runs(),
                "uplot_version": UPLOT_VERSION}

    @r.get("/now", dependencies=[Reader], response_model=dict[str, Any],
           summary="the last cycle of a run", responses=problem_responses(401, 404))
    def now(ui: Backend, run_id: RUN_ID) -> dict[str, Any]:
        return ui.now(run_id)

    @r.get("/plan", dependencies=[Reader], response_model=dict[str, Any],
           summary="the plan of a cycle (the last by default), re-solved",
           responses=problem_responses(401, 404, 409),
           description="The controller's `POST /solve` with the cycle's recorded state, ε̃, "
           "month's peak and solver and its forecast; 409 when there is no plan (released "
           "to local control) or no forecast for the step.")
    def plan(ui: Backend, run_id: RUN_ID,
             step: Annotated[int | None, Query(ge=0, le=10_000_000)] = None) -> dict[str, Any]:
        return ui.plan(run_id, step)

    @r.get("/history", dependencies=[Reader], response_model=dict[str, Any],
           summary="a run's signals over a period, downsampled",
           responses=problem_responses(401, 404),
           description=f"`group`: {', '.join(HISTORY_GROUPS)}. Half-open period "
           "`start_utc ≤ t < end_utc` (default: the whole run). Each series is cut into "
           "buckets of consecutive steps and keeps each bucket's minimum and maximum: at "
           "most `points` rows (default EMS_UI_HISTORY_POINTS).")
    def history(ui: Backend, run_id: RUN_ID,
                group: Annotated[HistoryGroup, Query()] = "temperatures",
                start_utc: Annotated[AwareDatetime | None, Query()] = None,
                end_utc: Annotated[AwareDatetime | None, Query()] = None,
                points: Annotated[int | None, Query(ge=16, le=20_000)] = None
                ) -> dict[str, Any]:
        if start_utc is not None and end_utc is not None and end_utc < start_utc:
            raise InvalidInput("end_utc must not be before start_utc", field="end_utc")
        return ui.history(run_id, group, start_utc, end_utc, points)

    @r.get("/models", dependencies=[Reader], response_model=list[dict[str, Any]],
           summary="every model: versions, aliases, lineage",
           responses=problem_responses(401))
    def models(ui: Backend) -> list[dict[str, Any]]:
        return ui.models()

    @r.get("/model-usage", dependencies=[Reader], response_model=dict[str, Any],
           summary="which model version decided which steps of a run",
           responses=problem_responses(401, 404))
    def model_usage(ui: Backend, run_id: RUN_ID) -> dict[str, Any]:
        return ui.model_usage(run_id)

    @r.get("/studies", dependencies=[Reader], response_model=list[dict[str, Any]],
           summary="the study reports in the data directory",
           responses=problem_responses(401))
    def studies(ui: Backend) -> list[dict[str, Any]]:
        return ui.studies()

    @r.get("/studies/{study}", dependencies=[Reader], response_model=dict[str, Any],
           summary="one study's tables and figures",
           responses=problem_responses(401, 404))
    def study(ui: Backend, study: StudyName) -> dict[str, Any]:
        return ui.study(study)

    @r.get("/studies/{study}/files/{name}", dependencies=[Reader],
           summary="a file of a study report (figure, CSV, markdown)",
           response_class=FileResponse, responses=problem_responses(401, 404))
    def study_file(ui: Backend, study: StudyName, name: StudyFile) -> FileResponse:
        return FileResponse(ui.study_file(study, name))

    @r.get("/events", dependencies=[Reader], summary="live updates (server-sent events)",
           response_class=StreamingResponse, responses=problem_responses(401),
           description="`text/event-stream`: an event `runs` with every run's `[status, "
           "last_step]` at once and whenever one changes (the datastore is asked every "
           "EMS_UI_POLL_S); a comment line as heartbeat. `limit`: close after that many "
           "events.")
    async def events(request: Request, ui: Backend,
                     limit: Annotated[int | None, Query(ge=1, le=1_000_000)] = None
                     ) -> StreamingResponse:
        return StreamingResponse(_event_stream(request, ui, settings.ui_poll_s, limit),
                                 media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    return r


async def _event_stream(request: Request, ui: UiBackend, poll_s: float,
                        limit: int | None) -> AsyncIterator[str]:
    sent, last, quiet_s = 0, None, 0.0
    while limit is None or sent < limit:
        if await request.is_disconnected():
            return
        try:
            marks: dict[str, Any] | None = await run_in_threadpool(ui.run_marks)
        except EmsError as exc:
            marks = None
            yield f"event: error\ndata: {json.dumps({'detail': str(exc.detail)})}\n\n"
            sent += 1
        if marks is not None and marks != last:
            last = marks
            body = {"at_utc": datetime.now(UTC).isoformat(), "runs": marks}
            yield f"event: runs\ndata: {json.dumps(body)}\n\n"
            sent, quiet_s = sent + 1, 0.0
        elif quiet_s >= SSE_HEARTBEAT_S:
            yield ": heartbeat\n\n"
            quiet_s = 0.0
        if limit is not None and sent >= limit:
            return
        await asyncio.sleep(poll_s)
        quiet_s += poll_s


def create_app(settings: UiSettings | None = None, *, ports: UiPorts | None = None) -> FastAPI:
    """The ui app: settings in, ports built (or given: a test's clients over in-process apps,
    not closed by the app), app returned."""
    settings = settings or UiSettings()
    owned = ports is None
    wired = ports if ports is not None else _ports(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # The history and "now" views read Parquet: import it now, not in the first request.
        await run_in_threadpool(importlib.import_module, "pyarrow.parquet")
        app.state.backend = UiBackend(load_building(settings.building_file), wired,
                                      settings.data_dir, settings.ui_history_points)
        try:
            yield
        finally:
            if owned:
                wired.close()

    async def ready(app: FastAPI) -> dict[str, bool]:
        backend = getattr(app.state, "backend", None)
        return {"datastore": backend is not None
                and await run_in_threadpool(backend.c.datastore.is_ready)}

    app = create_service_app(service="ui", settings=settings, description=DESCRIPTION,
                             lifespan=lifespan, ready_check=ready, dependency_unavailable=True)
    app.include_router(_api(settings))
    static = _static_dir()
    app.mount("/static", StaticFiles(directory=static), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(static / "index.html", headers={"Cache-Control": "no-cache"})

    return app


