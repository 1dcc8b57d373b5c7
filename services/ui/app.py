"""The ui service (issue 16): the operator's page and the JSON API it reads.

``create_app(settings)`` wires the typed clients of the other services in its lifespan;
nothing is built at import time. Run it with ``ems serve ui`` (port 8707) or as part of
``ems up``. Read-only towards the services: the page never writes to one. Its own state is
the login sessions (``auth.py``): ``POST /api/session`` (the login, checked by the shared
bearer-token guard) and ``POST /api/logout`` (by the session cookie it ends).

Auth (``EMS_API_TOKEN`` set): the page and its static files load without it; every
``/api/…`` read needs the session cookie the login sets (bound to the token, never holding
it; see ``auth.py``) or the bearer token as an ``Authorization`` header. Every answer carries
the security headers of ``headers.py``; report files are served only by the listing of
``reports.py``.
"""

from __future__ import annotations

import asyncio
import importlib
import json
import logging
import mimetypes
import secrets
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path as FilePath
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from starlette.background import BackgroundTask

from services.ui import UPLOT_VERSION
from services.ui.auth import (
    SESSION_COOKIE,
    Session,
    SessionStore,
    accepted_tokens,
    new_session,
    parse_session,
    session_value,
)
from services.ui.headers import REPORT_FILE_CSP, install_security_headers
from services.ui.reports import REPORT_FILE, REPORT_NAME
from services.ui.settings import UiSettings
from services.ui.views import HISTORY_GROUPS, UiBackend, UiPorts
from shared.auth import Principal, Requires, Scope, token_state
from shared.building import load_building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.gateway import GatewayClient
from shared.clients.twin import TwinClient
from shared.errors import EmsError, ErrorCode, InvalidInput
from shared.schemas.base import AwareDatetime
from shared.service import PUBLIC, create_service_app, problem_responses

log = logging.getLogger("resems.ui")

__all__ = ["SESSION_COOKIE", "create_app"]

LOGOUT_PATH = "/api/logout"
RUN_ID = Annotated[str, Query(pattern=r"^[A-Za-z0-9_.-]{1,64}$", description="run id")]
StudyName = Annotated[str, Path(
    pattern=REPORT_NAME.pattern, description="a study report listed by `GET /api/studies` "
    "(a folder of <data dir>/reports holding report.md; any other name is 404)")]
StudyFile = Annotated[str, Path(
    pattern=REPORT_FILE.pattern, description="a file the study lists in `files` (a figure, "
    "CSV, markdown or JSON file directly in its folder; any other name is 404)")]
REPORT_MEDIA_TYPES = ("image/png", "image/svg+xml", "text/csv", "text/markdown",
                      "application/json")
HistoryGroup = Literal["temperatures", "inputs", "residuals"]
"""The history view's signal groups (``views.HISTORY_GROUPS``)."""
HISTORY_PARAMS = (f"`group`: {', '.join(HISTORY_GROUPS)}. Half-open period `start_utc ≤ t < "
                  "end_utc` (default: the whole run), or `last_hours`: that many hours ending "
                  "with the run's last recorded step (the presets 24 h, 7 d, 30 d, a year).")


class HistoryQuery:
    """The parameters ``/api/history`` and ``/api/history.csv`` share (one definition, so the
    CSV of what is shown is asked for with the very parameters the chart was)."""

    def __init__(self, run_id: RUN_ID,
                 group: Annotated[HistoryGroup, Query()] = "temperatures",
                 start_utc: Annotated[AwareDatetime | None, Query()] = None,
                 end_utc: Annotated[AwareDatetime | None, Query()] = None,
                 points: Annotated[int | None, Query(ge=16, le=20_000)] = None,
                 last_hours: Annotated[float | None, Query(
                     gt=0, le=24 * 366 * 10, allow_inf_nan=False,
                     description="the period of that many hours ending with the run's last "
                     "recorded step (not with start_utc)")] = None) -> None:
        if start_utc is not None and end_utc is not None and end_utc < start_utc:
            raise InvalidInput("end_utc must not be before start_utc", field="end_utc")
        self.run_id, self.group, self.start_utc, self.end_utc = run_id, group, start_utc, end_utc
        self.points, self.last_hours = points, last_hours


SSE_HEARTBEAT_S = 15.0
"""A comment line this often keeps proxies from closing an idle event stream [s]."""

DESCRIPTION = """The operator's page of resEMS: the building now, the plan, the history, the
models and the studies, read from the other services' REST APIs (and the study reports in
the data directory). Read-only.

* `/` — the page; `/static/…` its scripts, styles and the vendored uPlot (MIT).
* `/api/…` — what the page reads (JSON); `/api/history.csv` — the history as CSV (what is
  shown, or every step of the range); `/api/events` — server-sent events when a run records a
  new step.
* `POST /api/session` with the bearer token — a session cookie for the page's reads;
  `POST /api/logout` — ends that session (in every ui worker) and clears the cookie.

Every answer carries a strict Content-Security-Policy, `X-Frame-Options: DENY`,
`X-Content-Type-Options: nosniff` and `Referrer-Policy: no-referrer`.
"""


# --- auth ---------------------------------------------------------------------------------

SESSION_READER = Principal("ui-session", frozenset({Scope.READ}))
"""A page's session acts with scope read, whatever the token its login presented."""


def _session_keys(request: Request) -> tuple[str, ...]:
    """What a session's MAC may be keyed with now: an accepted API token, or the store's
    HMAC of a named token that is live (so revoking or expiring it ends its sessions)."""
    keys = accepted_tokens(request.app.state.tokens)
    store = request.app.state.auth.store
    if store is not None:
        now = datetime.now(UTC)
        keys += tuple(t.hmac_sha256 for t in store.body().tokens if token_state(t, now) == "ok")
    return keys


def _cookie_session(request: Request) -> Session | None:
    """The request's session: its cookie proves a token accepted now, and it is logged in."""
    cookie = request.cookies.get(SESSION_COOKIE)
    if not cookie:
        return None
    session = parse_session(cookie, _session_keys(request), time.time())
    if session is None or not request.app.state.sessions.is_active(session):
        return None
    return session


def _bearer_token(request: Request) -> str | None:
    """The session key of the token the request presents as a bearer header, if accepted: the
    API token itself, or the store's HMAC of a named token (the cookie never holds either)."""
    given = request.headers.get("authorization", "")
    for token in accepted_tokens(request.app.state.tokens):
        if secrets.compare_digest(given.encode(), f"Bearer {token}".encode()):
            return token
    store = request.app.state.auth.store
    if store is not None and given.startswith("Bearer "):
        principal, _ = store.lookup(given[len("Bearer "):], datetime.now(UTC))
        if principal is not None:
            return store.digest(given[len("Bearer "):])
    return None


def session_principal(request: Request) -> Principal | None:
    """The principal of a request without a bearer header: its live session, a reader (the
    page only reads; the guard calls this for ``/api/…``, see ``create_service_app``)."""
    return SESSION_READER if _cookie_session(request) is not None else None


def _still_authorized(request: Request) -> bool:
    """Whether a long request (the event stream) may go on: its bearer token is still
    accepted (not rotated out, revoked or expired), or its session is still live."""
    auth = request.app.state.auth
    if not auth.enabled:
        return True
    header = request.headers.get("authorization", "")
    if header:
        return auth.authenticate(header)[0] is not None
    return _cookie_session(request) is not None


def _cookie_secure(settings: UiSettings, request: Request) -> bool:
    """``Secure`` when the ui is reached over TLS, serves TLS itself, or is told so (behind
    a TLS proxy)."""
    return settings.cookie_secure or request.url.scheme == "https"


def _backend(request: Request) -> UiBackend:
    return request.app.state.backend


Backend = Annotated[UiBackend, Depends(_backend)]


def _ports(settings: UiSettings) -> UiPorts:
    kw: dict[str, Any] = {"token": settings.client_token(), "timeout_s": settings.http_timeout_s,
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

    @r.get("/session", openapi_extra=PUBLIC, summary="is a login needed, and is there one",
           response_model=dict[str, Any])
    def get_session(request: Request) -> dict[str, Any]:
        required = request.app.state.auth.enabled
        return {"auth_required": required,
                "authenticated": not required or _cookie_session(request) is not None}

    @r.post("/session", dependencies=[Requires(Scope.READ)], status_code=204, summary="log in: a session cookie for the page",
            description="Needs a token as a bearer header: the API token or a named one of any "
            "scope; the session reads only (the shared guard checks the token; "
            "a wrong one is 401). Sets an HttpOnly, SameSite=Strict cookie (Secure over TLS "
            "or with EMS_UI_COOKIE_SECURE) valid for EMS_UI_SESSION_HOURS, as long as the "
            "token it was made with is accepted, until `POST /api/logout`. A session the "
            "request already had is ended. Body: none or `{}`.")
    def login(request: Request) -> Response:
        response = Response(status_code=204)
        if not request.app.state.auth.enabled:   # no token configured: the page is open
            return response
        token = _bearer_token(request)
        if token is None:   # the guard let it through, but it is not a token accepted now
            raise EmsError("a login needs the API bearer token", code=ErrorCode.UNAUTHORIZED)
        sessions: SessionStore = request.app.state.sessions
        before = _cookie_session(request)
        if before is not None:
            sessions.revoke(before)
        now_s = time.time()
        max_age = int(settings.ui_session_hours * 3600)
        session = new_session(int(now_s) + max_age)
        sessions.add(session, now_s)
        response.set_cookie(SESSION_COOKIE, session_value(token, session), max_age=max_age,
                            httponly=True, samesite="strict",
                            secure=_cookie_secure(settings, request), path="/")
        return response

    @r.post("/logout", openapi_extra=PUBLIC, status_code=204, summary="log out: end this session everywhere",
            description="Ends the session of the request's cookie in every ui worker (the "
            "session store in the data directory) and clears the cookie. Needs no bearer "
            "token: the cookie is the credential, and SameSite=Strict keeps other sites "
            "from sending it. Without a live session it only clears the cookie. Body: none "
            "or `{}`.")
    def logout(request: Request) -> Response:
        session = _cookie_session(request)
        if session is not None:
            request.app.state.sessions.revoke(session)
        response = Response(status_code=204)
        response.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict",
                               secure=_cookie_secure(settings, request))
        return response

    @r.get("/me", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="who the request acts for, and whether it may acknowledge alarms",
           responses=problem_responses(401),
           description="With the session cookie: the session (it only reads). With a bearer "
           "token: its principal; `operate` says whether it holds that scope (the page keeps "
           "such a token in memory for the acknowledgements, never in storage).")
    def me(request: Request) -> dict[str, Any]:
        principal: Principal = request.state.principal
        return {"principal": principal.name, "operate": principal.grants(Scope.OPERATE)}

    @r.get("/alarms", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="alarms, newest first, and the active ones' count and worst severity",
           responses=problem_responses(401),
           description="From the datastore's `GET /alarms`: `active=true` the open ones "
           "(default: all, at most `limit`). `active`, `unacknowledged` and `most_severe` "
           "are always of the open ones: what every view's header shows.")
    def alarms(ui: Backend, active: bool | None = None,
               limit: Annotated[int, Query(ge=1, le=1000)] = 200) -> dict[str, Any]:
        return ui.alarms(active, limit)

    @r.post("/alarms/{alarm_id}/ack", dependencies=[Requires(Scope.OPERATE)],
            response_model=dict[str, Any], summary="acknowledge an alarm",
            responses=problem_responses(401, 403, 404),
            description="Needs a bearer token with `operate` (a session cookie alone only "
            "reads: 403); the datastore is asked with that same token, so its record names "
            "the operator. Body: none.")
    def ack_alarm(request: Request, ui: Backend,
                  alarm_id: Annotated[int, Path(ge=1, le=2**31 - 1)]) -> dict[str, Any]:
        return ui.ack_alarm(alarm_id, request.headers.get("authorization"))

    @r.get("/overview", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="the building, the services' readiness and the runs",
           responses=problem_responses(401))
    def overview(ui: Backend) -> dict[str, Any]:
        return {"building": ui.building(), "services": ui.services(), "runs": ui.runs(),
                "uplot_version": UPLOT_VERSION}

    @r.get("/now", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="the last cycle of a run", responses=problem_responses(401, 404))
    def now(ui: Backend, run_id: RUN_ID) -> dict[str, Any]:
        return ui.now(run_id)

    @r.get("/plan", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="the plan of a cycle (the last by default), re-solved",
           responses=problem_responses(401, 404, 409),
           description="The controller's `POST /solve` with the cycle's recorded state, ε̃, "
           "month's peak and solver and its forecast: the recorded boundary of steps "
           "k..k+N−1, else the live simulation's forecast, else the run's data set in the "
           "data directory (`forecast_source` says which); 409 when there is no plan "
           "(released to local control) or no forecast for the step.")
    def plan(ui: Backend, run_id: RUN_ID,
             step: Annotated[int | None, Query(ge=0, le=10_000_000)] = None) -> dict[str, Any]:
        return ui.plan(run_id, step)

    @r.get("/history", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="a run's signals over a period, downsampled",
           responses=problem_responses(401, 404),
           description=HISTORY_PARAMS + " Each series is cut into buckets of consecutive "
           "steps and keeps each bucket's minimum and maximum: at most `points` rows (default "
           "EMS_UI_HISTORY_POINTS; the page asks for its chart's width in pixels, again for a "
           "zoomed range). `warmup_spans_s`: the period's warm-up steps as `[from, to)` "
           "UNIX seconds; `run_last_utc`: the run's last recorded step.")
    def history(ui: Backend, q: Annotated[HistoryQuery, Depends()]) -> dict[str, Any]:
        return ui.history(q.run_id, q.group, q.start_utc, q.end_utc, q.points, q.last_hours)

    @r.get("/history.csv", dependencies=[Requires(Scope.READ)],
           summary="a run's signals over a period as CSV: the buckets shown, or every step",
           response_class=StreamingResponse,
           responses={200: {"description": "CSV, `time_utc` (ISO 8601 UTC) first, then the "
                            "series of `GET /api/history` (an empty cell: no value)",
                            "content": {"text/csv": {}}},
                      **problem_responses(401, 404)},
           description=HISTORY_PARAMS + " `resolution=shown` (default): the rows `GET "
           "/api/history` answers for the same parameters, the same numbers. "
           "`resolution=full`: every recorded step of the period (with its `step`), "
           "streamed; a period of more than EMS_UI_CSV_MAX_ROWS steps (default 100,000) is "
           "refused with 422 before anything is sent.")
    def history_csv(ui: Backend, q: Annotated[HistoryQuery, Depends()],
                    resolution: Annotated[Literal["shown", "full"], Query()] = "shown"
                    ) -> StreamingResponse:
        chunks = ui.history_csv(q.run_id, q.group, q.start_utc, q.end_utc, q.points,
                                q.last_hours, full=resolution == "full",
                                max_rows=settings.ui_csv_max_rows)
        name = f"{q.run_id}-{q.group}-{resolution}.csv"   # run_id: [A-Za-z0-9_.-] only
        return StreamingResponse(chunks, media_type="text/csv; charset=utf-8",
                                 headers={"Content-Disposition": f'attachment; filename="{name}"',
                                          "Cache-Control": "no-store"})

    @r.get("/energy", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="energy and cost of a run per local day or month",
           responses=problem_responses(401, 404),
           description="From the run's recorded steps (warm-up excluded), by the report's "
           "own functions: grid import and export, CHP and boiler fuel, CHP electricity, PV, "
           "battery charge and discharge [kWh], the highest import [kW], energy cost and, per "
           "month, the peak's cost and the total [€]; `totals` are the run's KPIs as in the "
           "report's kpis.csv. Days and months are local in the building's time zone.")
    def energy(ui: Backend, run_id: RUN_ID,
               period: Annotated[Literal["day", "month"], Query()] = "day") -> dict[str, Any]:
        return ui.energy(run_id, period)

    @r.get("/models", dependencies=[Requires(Scope.READ)], response_model=list[dict[str, Any]],
           summary="every model: versions, aliases, lineage",
           responses=problem_responses(401))
    def models(ui: Backend) -> list[dict[str, Any]]:
        return ui.models()

    @r.get("/model-usage", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="which model version decided which steps of a run",
           responses=problem_responses(401, 404))
    def model_usage(ui: Backend, run_id: RUN_ID) -> dict[str, Any]:
        return ui.model_usage(run_id)

    @r.get("/studies", dependencies=[Requires(Scope.READ)], response_model=list[dict[str, Any]],
           summary="the study reports in the data directory",
           responses=problem_responses(401))
    def studies(ui: Backend) -> list[dict[str, Any]]:
        return ui.studies()

    @r.get("/studies/{study}", dependencies=[Requires(Scope.READ)], response_model=dict[str, Any],
           summary="one study's tables and figures",
           responses=problem_responses(401, 404))
    def study(ui: Backend, study: StudyName) -> dict[str, Any]:
        return ui.study(study)

    @r.get("/studies/{study}/files/{name}", dependencies=[Requires(Scope.READ)],
           summary="a file of a study report (figure, CSV, markdown)",
           response_class=StreamingResponse,
           responses={200: {"description": "the file, with a sandboxing CSP of its own",
                            "content": {t: {} for t in REPORT_MEDIA_TYPES}},
                      **problem_responses(401, 404)})
    def study_file(ui: Backend, study: StudyName, name: StudyFile) -> StreamingResponse:
        listed, opened = ui.study_file(study, name)
        media = mimetypes.guess_type(listed)[0] or "application/octet-stream"
        return StreamingResponse(
            opened.chunks(), media_type=media, background=BackgroundTask(opened.close),
            headers={"Content-Length": str(opened.size_bytes),
                     "Content-Security-Policy": REPORT_FILE_CSP})

    @r.get("/events", dependencies=[Requires(Scope.READ)], summary="live updates (server-sent events)",
           response_class=StreamingResponse, responses=problem_responses(401),
           description="`text/event-stream`: an event `runs` with every run's `[status, "
           "last_step]` at once and whenever one changes (the datastore is asked every "
           "EMS_UI_POLL_S); a comment line as heartbeat. `limit`: close after that many "
           "events. When the session ends (logout, the token no longer accepted) the stream "
           "sends an event `logout` and closes.")
    async def events(request: Request, ui: Backend,
                     limit: Annotated[int | None, Query(ge=1, le=1_000_000)] = None
                     ) -> StreamingResponse:
        return StreamingResponse(_event_stream(request, ui, settings.ui_poll_s, limit,
                                               lambda: _still_authorized(request)),
                                 media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store"})

    return r


async def _event_stream(request: Request, ui: UiBackend, poll_s: float,
                        limit: int | None, authorized: Callable[[], bool]
                        ) -> AsyncIterator[str]:
    sent, last, quiet_s = 0, None, 0.0
    while limit is None or sent < limit:
        if await request.is_disconnected():
            return
        # a stream outlives its first check: a logout or a rotated token ends it too
        if not await run_in_threadpool(authorized):
            yield "event: logout\ndata: {}\n\n"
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
                             lifespan=lifespan, ready_check=ready, dependency_unavailable=True,
                             open_writes=frozenset({LOGOUT_PATH}),
                             session_paths=frozenset({"/api/", "/", "/static/"}),
                             interactive_docs=False)
    app.state.sessions = SessionStore.in_data_dir(settings.data_dir)
    app.state.session_principal = session_principal
    # "/api/studies/..%2F" would be redirected to ".../..", which a browser then resolves
    # against the API; the page never needs a slash fixed, so a wrong path is just 404.
    app.router.redirect_slashes = False
    app.include_router(_api(settings))
    install_security_headers(app)
    static = _static_dir()
    app.mount("/static", StaticFiles(directory=static), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(static / "index.html", headers={"Cache-Control": "no-cache"})

    return app


