"""What every resEMS FastAPI app has (DESIGN §7): problem details, /health, /ready, auth, limits.

A service's ``create_app(settings)`` calls :func:`create_service_app` and adds its routers.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import sys
import tempfile
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from shared.audit_trail import COMPUTES_EXTENSION, AuditMiddleware, Deliver, trail_for
from shared.auth import (
    ANONYMOUS_READER,
    OPEN,
    Authenticator,
    Requires,
    TokenStore,
    declared_scope,
)
from shared.auth import Scope as AuthScope
from shared.errors import EmsError, ErrorCode
from shared.schemas.base import Health, Problem, Readiness
from shared.settings import ServiceSettings
from shared.version import package_version

log = logging.getLogger("resems")

PROBLEM_JSON = "application/problem+json"
CODE_VERSION = package_version()
"""The package version, in every OpenAPI document (runs record ``shared.version.code_version``)."""
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})
JSON_MEDIA_TYPES = ("application/json", "application/problem+json")

ReadyCheck = Callable[[FastAPI], Awaitable[dict[str, bool]]]

_HTTP_CODES = {
    404: ErrorCode.NOT_FOUND.value,
    405: ErrorCode.METHOD_NOT_ALLOWED.value,
    415: ErrorCode.UNSUPPORTED_MEDIA_TYPE.value,
}


def _finite(obj: Any) -> Any:
    """Make a structure JSON-safe: NaN/inf (which bad input may carry) become strings."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


PROBLEM_MEMBERS = frozenset({"type", "title", "status", "detail", "instance", "code"})
"""Members of a problem-details body that an error's ``extra`` must not override."""


def problem_response(
    status: int,
    title: str,
    detail: str | None = None,
    *,
    code: str | None = None,
    instance: str | None = None,
    headers: Mapping[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    # ``extra`` of an error relayed from another service carries that service's own
    # status/instance: this answer's members win.
    fields = {k: v for k, v in extra.items() if k not in PROBLEM_MEMBERS}
    body = Problem(
        title=title, status=status, detail=detail, code=code, instance=instance, **fields
    ).model_dump(exclude_none=True)
    return JSONResponse(_finite(jsonable_encoder(body)), status_code=status, media_type=PROBLEM_JSON,
                        headers=dict(headers) if headers else None)


def json_response(model: BaseModel, status_code: int = 200, *,
                  headers: Mapping[str, str] | None = None) -> Response:
    """A model as a JSON answer, serialized once by pydantic-core.

    For the per-step endpoints (issue 13): FastAPI would validate the returned model against
    the route's ``response_model`` again and then serialize it; the route keeps its
    ``response_model`` for the OpenAPI schema. The API models have no aliases, so the body is
    the one FastAPI would send.
    """
    return Response(model.model_dump_json(), status_code=status_code,
                    media_type="application/json", headers=headers)


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for err in exc.errors():
        out.append(
            {
                "loc": [str(p) for p in err.get("loc", ())],
                "msg": str(err.get("msg", "")),
                "type": str(err.get("type", "")),
            }
        )
    return out


def server_path_labels(settings: ServiceSettings) -> list[tuple[str, str]]:
    """Directories of this server an error message may name, each with the label an answer
    shows instead, most specific first: the data directory, the installed code, Python's,
    the home, temporary and working directories."""
    try:
        cwd = os.getcwd()
    except OSError:         # the working directory was removed
        cwd = "/"
    roots = [(os.path.abspath(settings.data_dir), "<data dir>"),
             (str(Path(__file__).resolve().parents[1]), "<install dir>"),
             (sys.prefix, "<python>"), (sys.base_prefix, "<python>"),
             (os.path.expanduser("~"), "~"), (tempfile.gettempdir(), "<tmp>"),
             (cwd, "<cwd>")]
    seen: dict[str, str] = {}
    for root, label in roots:
        if not os.path.isabs(root):
            continue    # "~" when there is no home directory
        for form in {os.path.normpath(root), os.path.realpath(root)}:
            if form != "/" and form not in seen:
                seen[form] = label
    return sorted(seen.items(), key=lambda kv: len(kv[0]), reverse=True)


def redact_paths(obj: Any, labels: list[tuple[str, str]]) -> Any:
    """Replace this server's directories in an error's texts (``detail`` and the members it
    carries) by labels: an answer tells a client what went wrong, not where files live.
    Domain errors keep their paths for the CLI and the logs; the HTTP answer does not."""
    if isinstance(obj, str):
        for root, label in labels:
            if root in obj:
                # not inside a longer name: /srv/data is not /srv/data-old
                obj = re.sub(re.escape(root) + r"(?![\w.-])", lambda _m, lb=label: lb, obj)
        return obj
    if isinstance(obj, dict):
        return {k: redact_paths(v, labels) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [redact_paths(v, labels) for v in obj]
    return obj


def _redacted(request: Request, obj: Any) -> Any:
    return redact_paths(obj, server_path_labels(request.app.state.settings))


def _retry_after(exc: EmsError) -> dict[str, str] | None:
    """``Retry-After`` (RFC 9110 §10.2.3, whole seconds) for a 503 or 429 whose error says
    when to come back (``retry_after_s``), so a generic HTTP client backs off too."""
    wait_s = exc.extra.get("retry_after_s")
    if exc.status not in (429, 503) or not isinstance(wait_s, int | float) \
            or isinstance(wait_s, bool) or not math.isfinite(wait_s) or wait_s < 0:
        return None
    return {"Retry-After": str(math.ceil(wait_s))}


def install_problem_handlers(app: FastAPI) -> None:
    """Every error leaves the app as RFC 9457 problem details; no traceback ever does."""

    @app.exception_handler(EmsError)
    async def _ems(request: Request, exc: EmsError) -> JSONResponse:
        return problem_response(
            exc.status,
            exc.code.value.replace("_", " "),
            _redacted(request, exc.detail),
            code=exc.code.value,
            instance=str(request.url.path),
            headers=_retry_after(exc),
            **_redacted(request, exc.extra),
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
        errors = _redacted(request, errors)
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        detail = f"{'.'.join(first['loc'])}: {first['msg']}"
        return problem_response(
            422,
            "invalid input",
            detail,
            code=ErrorCode.INVALID_INPUT.value,
            instance=str(request.url.path),
            errors=errors,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # Starlette's own 404 (no such path) and 405 (with its Allow header, RFC 9110 §15.5.6)
        if exc.status_code == 400:
            # FastAPI's "error parsing the body" (e.g. a body that is not UTF-8): bad input
            return problem_response(
                422, "invalid input",
                _redacted(request, f"the request body cannot be read: {exc.detail}"),
                code=ErrorCode.INVALID_INPUT.value, instance=str(request.url.path))
        code = _HTTP_CODES.get(exc.status_code)
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            # Starlette names the methods of the first route on the path; a path served by
            # several routes (GET and POST /runs) has all of theirs.
            headers["Allow"] = ", ".join(_allowed_methods(request))
        detail = _redacted(request, str(exc.detail))
        return problem_response(
            exc.status_code, detail, detail, code=code,
            instance=str(request.url.path), headers=headers,
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s", request.url.path)
        return problem_response(
            500,
            "internal error",
            f"{type(exc).__name__}: the error was logged",
            code=ErrorCode.INTERNAL.value,
            instance=str(request.url.path),
        )


def _allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app answers on the request's path."""
    methods: set[str] = set()
    for route in request.app.routes:
        match, _ = route.matches(request.scope)
        if match is not Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


OPEN_PATHS = frozenset({"/health", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"})
"""Paths any client may read without a token: liveness and the API's own description."""
PUBLIC = {"x-ems-public": True}
"""``openapi_extra`` of a route that checks its own credential (the ui's logout): no scope."""
COMPUTES = {COMPUTES_EXTENSION: True}
"""``openapi_extra`` of a POST that only computes and changes nothing (predict, solve,
training data, the residual oracle): the request audit trail does not record it."""


class GuardMiddleware:
    """Pure ASGI middleware: who the request is (bearer token → principal) and a body size cap.

    When a token is configured every request but :data:`OPEN_PATHS` needs one — reads too —
    else 401 (the reason, never the token, is counted and logged rate-limited); the principal
    goes to ``request.state.principal`` for the route's ``Requires(scope)`` (403 when short of
    it). ``EMS_ALLOW_ANONYMOUS_READS`` lets GET/HEAD through as a reader without a token.
    ``session_paths``: paths (a trailing ``/`` for a prefix) whose requests without a bearer
    header the app authenticates itself (the ui's session cookie, its logout).
    Oversized bodies are refused with 413 before any handler runs, so nothing changes.
    """

    def __init__(self, app: ASGIApp, *, auth: Authenticator, service: str, max_body_bytes: int,
                 session_paths: frozenset[str] = frozenset()) -> None:
        self.app = app
        self.auth = auth
        self.service = service
        self.max_body_bytes = max_body_bytes
        self.session_paths = session_paths

    def _session_path(self, path: str) -> bool:
        return path in self.session_paths or any(
            p.endswith("/") and path.startswith(p) for p in self.session_paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode().lower(): v.decode() for k, v in scope.get("headers", [])}
        path = scope.get("path", "")
        state = scope.setdefault("state", {})
        if not self.auth.enabled:
            state["principal"] = OPEN
        elif path not in OPEN_PATHS:
            authorization = headers.get("authorization", "")
            principal, reason = self.auth.authenticate(authorization)
            if principal is None and reason == "missing" and self._session_path(path):
                pass    # the app checks its own credential (a session cookie)
            elif (principal is None and reason == "missing" and scope["method"] in SAFE_METHODS
                  and self.auth.allow_anonymous_reads):
                principal = ANONYMOUS_READER
            elif principal is None:
                self.auth.failed(self.service, reason, path)
                state["auth_refused"] = reason      # for the audit trail: why, never the token
                detail = {"missing": "this request needs a bearer token (reads included)",
                          "unknown": "the bearer token is not known",
                          "expired": "the bearer token has expired",
                          "revoked": "the bearer token was revoked"}[reason]
                resp = problem_response(401, "unauthorized", detail,
                                        code=ErrorCode.UNAUTHORIZED.value, instance=path,
                                        headers={"WWW-Authenticate": "Bearer"})
                await resp(scope, receive, send)
                return
            state["principal"] = principal
        length = headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > self.max_body_bytes:
            await self._too_large(scope, receive, send, path)
            return
        if scope["method"] in BODY_METHODS and not _json_content_type(headers):
            resp = problem_response(
                415, "unsupported media type",
                f"request bodies are JSON (Content-Type: application/json), not "
                f"{headers.get('content-type')!r}",
                code=ErrorCode.UNSUPPORTED_MEDIA_TYPE.value, instance=path,
            )
            await resp(scope, receive, send)
            return
        received = 0
        too_large = False

        async def limited_receive() -> Message:
            nonlocal received, too_large
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    too_large = True
                    raise _BodyTooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _BodyTooLarge:
            await self._too_large(scope, receive, send, path)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send, path: str) -> None:
        resp = problem_response(
            413, "payload too large", f"request bodies are limited to {self.max_body_bytes} bytes",
            code=ErrorCode.PAYLOAD_TOO_LARGE.value, instance=path,
        )
        await resp(scope, receive, send)


class _BodyTooLarge(Exception):
    pass


def _json_content_type(headers: Mapping[str, str]) -> bool:
    """A request without a Content-Type passes (FastAPI then answers 422 for a body it needs);
    one with a type other than JSON is refused with 415."""
    given = headers.get("content-type")
    if given is None:
        return True
    media = given.split(";", 1)[0].strip().lower()
    return media in JSON_MEDIA_TYPES or (media.startswith("application/")
                                         and media.endswith("+json"))


# ---------------------------------------------------------------------------- OpenAPI

PROBLEM_SCHEMA = "ProblemDetails"
PROBLEM_REF = f"#/components/schemas/{PROBLEM_SCHEMA}"
STATUS_MEANINGS: dict[int, str] = {
    401: "the bearer token is missing, unknown, expired or revoked",
    403: "the token lacks the scope this operation needs (its security requirement)",
    404: "no such resource (the problem names it)",
    405: "the path does not have this method; `Allow` lists the ones it has",
    409: "the request conflicts with the stored state (the problem names what)",
    410: "the resource was deleted; the problem carries its record",
    413: "the request body exceeds the service's limit (EMS_MAX_BODY_BYTES)",
    415: "the request body is not JSON",
    422: "a value is malformed, out of range or impossible (the problem names the field)",
    503: "a dependency (database or another service) is unreachable; retry later",
}

_REPLACED_SCHEMAS = ("HTTPValidationError", "ValidationError", "Problem")


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` of a route: the error statuses it answers beyond the generic ones
    (401, 404, 413, 415, 422), as problem details; e.g. ``problem_responses(409)``."""
    return {code: {"description": STATUS_MEANINGS[code]} for code in codes}


def _problem_content() -> dict[str, Any]:
    return {PROBLEM_JSON: {"schema": {"$ref": PROBLEM_REF}}}


def _is_problem_response(response: dict[str, Any]) -> bool:
    """A declared error answer without its own content, or with FastAPI's default."""
    content = response.get("content")
    if not content:
        return True
    refs = {str(c.get("schema", {}).get("$ref", "")).rsplit("/", 1)[-1] for c in content.values()}
    return refs <= {*_REPLACED_SCHEMAS, PROBLEM_SCHEMA}


def declare_problem_responses(schema: dict[str, Any], *, auth: bool,
                              dependency_unavailable: bool) -> dict[str, Any]:
    """Make an OpenAPI document say what the app answers (DESIGN §7, §10).

    Every operation declares, as ``application/problem+json`` with the ``ProblemDetails``
    schema: 401 and 403 when a token is configured (each operation's security requirement
    names the scope it needs: ``Requires``), 404 when the path names a resource, 413 and 415 when it takes a body,
    422 when it takes parameters or a body, 503 when the service depends on something that
    may be unreachable — and what its route declares itself (409, 410, …). Error answers the
    route declared with FastAPI's default schema are rewritten to problem details. An
    operation marked :data:`PUBLIC` checks its own credential: an empty security requirement.
    """
    components = schema.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    problem = Problem.model_json_schema()
    problem["title"] = PROBLEM_SCHEMA
    problem["description"] = ("RFC 9457 problem details; `code` is the resEMS error code and "
                              "further members name the offending field, step or resource.")
    schemas[PROBLEM_SCHEMA] = problem
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            if not isinstance(op, dict) or method.upper() not in {
                    "GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"}:
                continue
            responses: dict[str, Any] = op.setdefault("responses", {})
            codes: set[int] = set()
            if op.pop("x-ems-public", False) or path in OPEN_PATHS:
                op["security"] = []     # checks its own credential, or none is needed
            elif auth and declared_scope(op) is not None:
                codes |= {401, 403}
            if "{" in path:
                codes.add(404)
            if "requestBody" in op:
                codes |= {413, 415}
            if op.get("parameters") or "requestBody" in op:
                codes.add(422)
            if dependency_unavailable and path != "/health":
                codes.add(503)
            for status in sorted(codes):
                responses.setdefault(str(status), {"description": STATUS_MEANINGS[status]})
            for key, response in responses.items():
                if key[:1] in "45" and _is_problem_response(response):
                    response["content"] = _problem_content()
                    if not response.get("description") or response["description"] in {
                            "Validation Error", "Unprocessable Content"}:
                        response["description"] = STATUS_MEANINGS.get(int(key), "error")
    text = json.dumps(schema)
    for name in _REPLACED_SCHEMAS:
        if f'"#/components/schemas/{name}"' not in text:
            schemas.pop(name, None)
    return schema


# ------------------------------------------------------------------------------- factory

PROTOCOL_NOTE = """

**Errors** are RFC 9457 problem details (`application/problem+json`, schema
`ProblemDetails`) with a resEMS `code`; every operation lists the statuses it can answer.
A method a path does not have is answered 405 with an `Allow` header; a body that is not
JSON, 415; a body over the size limit, 413. When the service has a token (the API token or a
token store), every request but `/health` and this document needs a bearer token — reads
too — else 401; each operation's security requirement names the scope it needs (`read`,
`operate`, `control`, `train`, `admin`; every scope implies `read`, `admin` all), else 403.
The stack's API token (the data directory's token file under `ems up`; after `ems token
rotate` the old one is still accepted for its grace period, `EMS_TOKEN_GRACE_S`) has scope
`admin`; `ems token create NAME --scope …` makes named ones."""


def create_service_app(
    *,
    service: str,
    settings: ServiceSettings,
    description: str,
    lifespan: Callable[[FastAPI], AbstractAsyncContextManager[None]] | None = None,
    ready_check: ReadyCheck | None = None,
    version: str = CODE_VERSION,
    dependency_unavailable: bool = False,
    open_writes: frozenset[str] = frozenset(),
    session_paths: frozenset[str] = frozenset(),
    interactive_docs: bool = True,
    audit_deliver: Deliver | None = None,
) -> FastAPI:
    """A FastAPI app with problem details, ``/health``, ``/ready``, auth and a body limit.

    ``dependency_unavailable``: the service needs a database or another service, so every
    operation but ``/health`` may answer 503 (declared in the OpenAPI document).
    ``open_writes``, ``session_paths``: paths (``/`` at the end: a prefix) whose requests
    without a bearer header the guard leaves to the app's own check (``session_principal``
    in ``app.state``: the ui's session cookie).
    ``interactive_docs``: serve ``/docs`` and ``/redoc`` (they load their scripts from a
    CDN and run inline ones; the ui, with its strict CSP, does without them).
    ``audit_deliver``: where the request audit trail goes (``shared.audit_trail``; the
    datastore's own database); default: the configured datastore, else memory only.
    """
    docs = {} if interactive_docs else {"docs_url": None, "redoc_url": None}
    trail = trail_for(service, settings, audit_deliver)

    @asynccontextmanager
    async def with_trail(app: FastAPI) -> AsyncIterator[None]:
        async with contextlib.AsyncExitStack() as stack:
            if lifespan is not None:
                await stack.enter_async_context(lifespan(app))
            try:
                yield
            finally:
                # what is queued goes out in one more try, before the service's own resources
                # (the datastore's database) close, and not held up by a datastore that is
                # down (it may stop first): a shutdown stays within its grace period
                await run_in_threadpool(trail.close, 2.0)

    app = FastAPI(
        title=f"resEMS {service}",
        description=description + PROTOCOL_NOTE,
        version=version,
        lifespan=with_trail,
        **docs,
    )
    app.state.settings = settings
    app.state.audit_trail = trail
    # the one token source of the app: the guard checks with it, the ui's login signs with it
    tokens = app.state.tokens = settings.api_tokens()
    store = TokenStore(settings.token_store_file) if settings.token_store_file else None
    auth = app.state.auth = Authenticator(tokens, store,
                                          allow_anonymous_reads=settings.allow_anonymous_reads)
    install_problem_handlers(app)
    app.add_middleware(GuardMiddleware, auth=auth, service=service,
                       max_body_bytes=settings.max_body_bytes,
                       session_paths=open_writes | session_paths)
    # outside the guard: its refusals are recorded too
    app.add_middleware(AuditMiddleware, trail=trail, service=service)

    def openapi() -> dict[str, Any]:
        # Built on first use, after the service has added its routes.
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version,
                                 openapi_version=app.openapi_version,
                                 description=app.description, routes=app.routes)
            app.openapi_schema = declare_problem_responses(
                schema, auth=auth.enabled, dependency_unavailable=dependency_unavailable)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.get("/health", response_model=Health, tags=["meta"], summary="liveness",
             openapi_extra=PUBLIC)
    async def health() -> Health:
        return Health(service=service, version=version)

    @app.get("/ready", response_model=Readiness, tags=["meta"], summary="dependencies reachable",
             dependencies=[Requires(AuthScope.READ)],
             responses={503: {"model": Readiness,
                              "description": "a dependency is not reachable (see `checks`)"}})
    async def ready() -> JSONResponse:
        checks = await ready_check(app) if ready_check else {}
        ok = all(checks.values())
        body = Readiness(ready=ok, checks=checks, detail={"audit": trail.status()})
        return JSONResponse(body.model_dump(), status_code=200 if ok else 503)

    return app
