"""The HTTP session a service client uses when it is given a URL: a urllib3 connection pool.

The services call each other several times per control step, and the client side of a request
costs CPU as much as the server side: httpx took about 0.85 ms of CPU per request here, urllib3
0.4 ms (issue 13, ``benchmarks/bench_sil.py``). :class:`PooledSession` offers the part of
``httpx.Client`` that :class:`~shared.clients.base.ServiceClient` uses (``request``, ``get``,
``close``) over a urllib3 pool with kept-alive connections, answers :class:`Answer` objects
(the part of ``httpx.Response`` the clients read: building an ``httpx.Response`` and its
``httpx.Request`` for every answer cost ~0.13 ms of CPU a request here), and raises httpx's
exception types, so the client's error handling (a broken kept-alive connection retried once,
a timeout or a refused connection → ``Unavailable``) is the same for both. Tests still hand a
client an ``httpx.Client`` (``fastapi.testclient.TestClient``).

An ``https://`` URL is verified (certificate chain and host name) against the CA of the
:class:`~shared.tls.ClientTls` given (``EMS_TLS_CA_FILE``), else the system's trust store; a
failed verification is an ``httpx.ConnectError`` that says which CA it was checked with.
"""

from __future__ import annotations

import json
import ssl
from collections.abc import Mapping
from typing import Any
from urllib.parse import urlencode, urlsplit

import httpx
import urllib3
from urllib3.exceptions import (
    ConnectTimeoutError,
    HTTPError,
    NewConnectionError,
    ProtocolError,
    ReadTimeoutError,
    SSLError,
)

from shared.tls import ClientTls

POOL_CONNECTIONS = 8
"""Kept-alive connections per client (threads sharing one client beyond this open more)."""


class Answer:
    """An HTTP answer: status, headers (case-insensitive), body; ``text`` and ``json()`` as
    ``httpx.Response`` has them."""

    __slots__ = ("content", "headers", "status_code")

    def __init__(self, status_code: int, headers: Mapping[str, str], content: bytes) -> None:
        self.status_code = status_code
        self.headers = headers
        self.content = content

    @property
    def text(self) -> str:
        return self.content.decode("utf-8", errors="replace")

    def json(self) -> Any:
        return json.loads(self.content)


class PooledSession:
    """``request``/``get``/``close`` of ``httpx.Client`` over one urllib3 connection pool."""

    def __init__(self, base_url: str, *, timeout_s: float,
                 pool_connections: int = POOL_CONNECTIONS, tls: ClientTls | None = None) -> None:
        """``tls``: what an ``https://`` URL is verified with (None: the system's CAs)."""
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"not an http(s) URL: {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self._prefix = parts.path.rstrip("/")
        self._tls = tls or ClientTls()
        pool_cls: type[urllib3.HTTPConnectionPool] = urllib3.HTTPConnectionPool
        kw: dict[str, Any] = {}
        if parts.scheme == "https":
            pool_cls, kw = urllib3.HTTPSConnectionPool, self._tls.urllib3_kwargs()
        self._pool = pool_cls(
            parts.hostname, parts.port or (443 if parts.scheme == "https" else 80),
            maxsize=pool_connections, block=False, retries=False,
            timeout=urllib3.Timeout(connect=timeout_s, read=timeout_s), **kw)

    def request(self, method: str, path: str, *, headers: Mapping[str, str] | None = None,
                params: Mapping[str, Any] | None = None, content: str | bytes | None = None,
                timeout: float | None = None) -> Answer:
        url = self._prefix + path
        if params:
            url += "?" + urlencode({k: _param(v) for k, v in params.items()}, doseq=True)
        body = content.encode() if isinstance(content, str) else content
        kwargs: dict[str, Any] = {}
        if timeout is not None:
            kwargs["timeout"] = urllib3.Timeout(connect=timeout, read=timeout)
        try:
            resp = self._pool.urlopen(method, url, body=body, headers=dict(headers or {}),
                                      redirect=False, preload_content=True, **kwargs)
        except (ConnectTimeoutError, ReadTimeoutError) as exc:
            raise httpx.TimeoutException(str(exc), request=self._failed(method, url)) from exc
        except SSLError as exc:
            trusted = (f"the CA in {self._tls.ca_file}" if self._tls.ca_file is not None
                       else "the system's CAs (EMS_TLS_CA_FILE unset)")
            raise httpx.ConnectError(f"TLS with {self.base_url} failed, verified against "
                                     f"{trusted}: {_ssl_reason(exc)}",
                                     request=self._failed(method, url)) from exc
        except NewConnectionError as exc:
            raise httpx.ConnectError(str(exc), request=self._failed(method, url)) from exc
        except ProtocolError as exc:
            # a kept-alive connection the server closed, reset or dropped mid-answer
            raise httpx.RemoteProtocolError(str(exc), request=self._failed(method, url)) from exc
        except HTTPError as exc:
            raise httpx.TransportError(str(exc), request=self._failed(method, url)) from exc
        return Answer(resp.status, resp.headers, resp.data)

    def _failed(self, method: str, url: str) -> httpx.Request:
        """The request an httpx exception names (built only when one is raised)."""
        return httpx.Request(method, self.base_url + url)

    def get(self, path: str) -> Answer:
        return self.request("GET", path)

    def close(self) -> None:
        self._pool.close()


def _ssl_reason(exc: SSLError) -> str:
    """The innermost reason of a TLS failure (``certificate verify failed: …``)."""
    reason: BaseException = exc
    while reason.args and isinstance(reason.args[0], BaseException):
        reason = reason.args[0]
    if isinstance(reason, ssl.SSLCertVerificationError):
        return f"certificate verify failed: {reason.verify_message}"
    return str(reason)


def _param(value: Any) -> Any:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return [_param(v) for v in value]
    return value
