"""What every resEMS FastAPI app has (DESIGN §7): problem details, /health, /ready, auth, limits.

A service's ``create_app(settings)`` calls :func:`create_service_app` and adds its routers.
"""

from __future__ import annotations

import logging
import math
import secrets
from collections.abc import Awaitable, Callable
from contextlib import AbstractAsyncContextManager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from shared.errors import EmsError, ErrorCode
from shared.schemas.base import Health, Problem, Readiness
from shared.settings import ServiceSettings

log = logging.getLogger("resems")

PROBLEM_JSON = "application/problem+json"
CODE_VERSION = "0.1.0"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

ReadyCheck = Callable[[FastAPI], Awaitable[dict[str, bool]]]


def _finite(obj: Any) -> Any:
    """Make a structure JSON-safe: NaN/inf (which bad input may carry) become strings."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def problem_response(
    status: int,
    title: str,
    detail: str | None = None,
    *,
    code: str | None = None,
    instance: str | None = None,
    **extra: Any,
) -> JSONResponse:
    body = Problem(
        title=title, status=status, detail=detail, code=code, instance=instance, **extra
    ).model_dump(exclude_none=True)
    return JSONResponse(_finite(jsonable_encoder(body)), status_code=status, media_type=PROBLEM_JSON)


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


def install_problem_handlers(app: FastAPI) -> None:
    """Every error leaves the app as RFC 9457 problem details; no traceback ever does."""

    @app.exception_handler(EmsError)
    async def _ems(request: Request, exc: EmsError) -> JSONResponse:
        return problem_response(
            exc.status,
            exc.code.value.replace("_", " "),
            exc.detail,
            code=exc.code.value,
            instance=str(request.url.path),
            **exc.extra,
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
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
        return problem_response(
            exc.status_code, str(exc.detail), str(exc.detail), instance=str(request.url.path)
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


class GuardMiddleware:
    """Pure ASGI middleware: bearer-token auth on state-changing requests and a body size cap.

    Oversized bodies are refused with 413 before any handler runs, so nothing changes.
    """

    def __init__(self, app: ASGIApp, *, api_token: str | None, max_body_bytes: int) -> None:
        self.app = app
        self.api_token = api_token
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode().lower(): v.decode() for k, v in scope.get("headers", [])}
        path = scope.get("path", "")
        if self.api_token and scope["method"] not in SAFE_METHODS:
            given = headers.get("authorization", "")
            expected = f"Bearer {self.api_token}"
            if not secrets.compare_digest(given.encode(), expected.encode()):
                resp = problem_response(
                    401, "unauthorized", "this request needs the API bearer token",
                    code=ErrorCode.UNAUTHORIZED.value, instance=path,
                )
                await resp(scope, receive, send)
                return
        length = headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > self.max_body_bytes:
            await self._too_large(scope, receive, send, path)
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


def create_service_app(
    *,
    service: str,
    settings: ServiceSettings,
    description: str,
    lifespan: Callable[[FastAPI], AbstractAsyncContextManager[None]] | None = None,
    ready_check: ReadyCheck | None = None,
    version: str = CODE_VERSION,
) -> FastAPI:
    """A FastAPI app with problem details, ``/health``, ``/ready``, auth and a body limit."""
    app = FastAPI(
        title=f"resEMS {service}",
        description=description,
        version=version,
        lifespan=lifespan,
        responses={
            422: {"model": Problem, "description": "invalid input (problem details)"},
            "4XX": {"model": Problem, "description": "client error (problem details)"},
        },
    )
    app.state.settings = settings
    install_problem_handlers(app)
    app.add_middleware(
        GuardMiddleware, api_token=settings.api_token, max_body_bytes=settings.max_body_bytes
    )

    @app.get("/health", response_model=Health, tags=["meta"], summary="liveness")
    async def health() -> Health:
        return Health(service=service, version=version)

    @app.get("/ready", response_model=Readiness, tags=["meta"], summary="dependencies reachable")
    async def ready() -> JSONResponse:
        checks = await ready_check(app) if ready_check else {}
        ok = all(checks.values())
        body = Readiness(ready=ok, checks=checks)
        return JSONResponse(body.model_dump(), status_code=200 if ok else 503)

    return app
