"""The base of every typed service client: token, timeouts, problem details → typed errors.

A client built from a URL talks through a urllib3 connection pool
(:class:`~shared.clients.transport.PooledSession`, half httpx's CPU per request); tests pass a
``fastapi.testclient.TestClient`` (an ``httpx.Client``) to talk to an app in-process. Either
answers objects with ``status_code``, ``headers``, ``content``, ``text`` and ``json()``
(:class:`HttpAnswer`) and raises httpx's exceptions. Answers are validated by pydantic-core
straight from their bytes (one pass instead of ``json.loads`` and a validation of the result).
"""

from __future__ import annotations

from typing import Any, Protocol, TypeVar

import httpx
from pydantic import BaseModel

from shared.clients.transport import POOL_CONNECTIONS, PooledSession
from shared.errors import EmsError, ErrorCode, Unavailable, error_from_code
from shared.tls import ClientTls
from shared.tokens import TokenSource

M = TypeVar("M", bound=BaseModel)

# Sent again once when the connection broke under them (a keep-alive connection the server had
# just closed: "connection reset by peer", "server disconnected without sending a response").
# POSTs opt in per call (``idempotent=True``); DELETE is not repeated (a second one is a 404).
IDEMPOTENT_METHODS = frozenset({"GET", "HEAD", "OPTIONS", "PUT"})
_BROKEN_CONNECTION = (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)


class HttpAnswer(Protocol):
    """What a client reads of an answer: ``httpx.Response`` or the pooled session's
    :class:`~shared.clients.transport.Answer`."""

    @property
    def status_code(self) -> int: ...

    @property
    def headers(self) -> Any: ...

    @property
    def content(self) -> bytes: ...

    @property
    def text(self) -> str: ...

    def json(self) -> Any: ...


class HttpSession(Protocol):
    """What a client needs of its HTTP session: ``httpx.Client`` or :class:`PooledSession`."""

    def request(self, method: str, url: str, *, headers: Any = None, params: Any = None,
                content: Any = None) -> HttpAnswer: ...

    def get(self, url: str) -> HttpAnswer: ...

    def close(self) -> None: ...


class ServiceClient:
    """Common plumbing; subclasses add one typed method per endpoint."""

    service = "service"

    def __init__(
        self,
        base_url: str | None = None,
        *,
        token: str | TokenSource | None = None,
        timeout_s: float = 30.0,
        http: HttpSession | None = None,
        connections: int = POOL_CONNECTIONS,
        tls: ClientTls | None = None,
    ) -> None:
        """``connections``: kept-alive connections of a client built from ``base_url``;
        ``token``: a fixed one, or a source asked before each request (a token file, so a
        rotation reaches a running client too); ``tls``: the CA an ``https://`` ``base_url``
        is verified with and the client certificate to show (``ServiceSettings.client_tls()``;
        None: the system's CAs)."""
        if http is None:
            if base_url is None:
                raise ValueError("give a base_url or an httpx.Client")
            http = PooledSession(base_url, timeout_s=timeout_s, pool_connections=connections,
                                 tls=tls)
        self._http: HttpSession = http
        self._token = token

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> ServiceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _headers(self) -> dict[str, str]:
        token = self._token if self._token is None or isinstance(self._token, str) \
            else self._token.current()
        return {"Authorization": f"Bearer {token}"} if token else {}

    def request(self, method: str, path: str, *, idempotent: bool | None = None,
                **kwargs: Any) -> HttpAnswer:
        """Send a request; a problem-details answer is raised as the matching typed error.

        An idempotent request (by its method, or ``idempotent=True``) whose connection broke
        is sent once more on a fresh connection; timeouts and refused connections are not.
        """
        headers = {**self._headers(), **kwargs.pop("headers", {})}
        again = method.upper() in IDEMPOTENT_METHODS if idempotent is None else idempotent
        while True:
            try:
                resp = self._http.request(method, path, headers=headers, **kwargs)
                break
            except _BROKEN_CONNECTION as exc:
                if not again:
                    raise Unavailable(f"{self.service} unreachable: {exc}",
                                      service=self.service) from exc
                again = False
            except (httpx.TransportError, OSError) as exc:
                raise Unavailable(f"{self.service} unreachable: {exc}",
                                  service=self.service) from exc
        if resp.status_code >= 400:
            raise _error_from_response(self.service, resp)
        return resp

    def get_model(self, path: str, model: type[M], **kwargs: Any) -> M:
        return model.model_validate_json(self.request("GET", path, **kwargs).content)

    def send_model(
        self, method: str, path: str, body: BaseModel | None, model: type[M], **kwargs: Any
    ) -> M:
        """Send ``body`` as JSON, validate the answer as ``model`` (kwargs go to ``request``)."""
        if body is not None:
            kwargs["content"] = body.model_dump_json()
            kwargs.setdefault("headers", {})["Content-Type"] = "application/json"
        return model.model_validate_json(self.request(method, path, **kwargs).content)

    def health(self) -> dict[str, Any]:
        return dict(self.request("GET", "/health").json())

    def is_ready(self) -> bool:
        try:
            # /ready is a read: it needs the token like any other
            answer = self._http.request("GET", "/ready", headers=self._headers())
            return bool(answer.json().get("ready"))
        except (httpx.HTTPError, OSError, ValueError):
            return False


def _error_from_response(service: str, resp: HttpAnswer) -> EmsError:
    try:
        body = resp.json()
    except ValueError:
        body = {}
    detail = str(body.get("detail") or body.get("title") or resp.text[:200])
    code = body.get("code")
    if code is None:
        code = {404: "not_found", 409: "conflict", 410: "gone", 401: "unauthorized", 403: "forbidden",
                413: "payload_too_large", 415: "unsupported_media_type",
                422: "invalid_input", 503: "unavailable"}.get(resp.status_code, "internal")
    extra = {k: v for k, v in body.items()
             if k not in {"detail", "code", "title", "type", "status", "instance"}}
    err = error_from_code(code, f"{service}: {detail}", **extra)
    if err.code is ErrorCode.INTERNAL and resp.status_code >= 500:
        return Unavailable(f"{service} failed: {detail}", status_code=resp.status_code,
                           service=service)
    if err.code is ErrorCode.UNAVAILABLE:
        # the service that was away: the one that answered, or the one it relays (a
        # controller's 503 from its datastore names the datastore)
        err.extra.setdefault("service", service)
    return err
