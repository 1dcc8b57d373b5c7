"""Security headers on every answer of the ui (issue 28).

The page (``static/``) is one HTML file, its own script and stylesheet and the vendored uPlot:
no inline script, no inline style attribute (``app.js`` sets styles through the CSSOM, which
CSP does not govern), no other origin. So the policy allows only the page's own origin, plus
``data:`` images for the empty favicon ``index.html`` declares so that the browser asks for
no ``/favicon.ico``. Trusted Types are required: neither ``app.js`` nor uPlot writes HTML
from strings, so a script sink being used at all would be a bug.
"""

from __future__ import annotations

from starlette.applications import Starlette
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

PAGE_CSP = "; ".join((
    "default-src 'self'",
    "script-src 'self'",
    "style-src 'self'",
    "img-src 'self' data:",
    "connect-src 'self'",
    "font-src 'self'",
    "object-src 'none'",
    "base-uri 'none'",
    "form-action 'self'",
    "frame-ancestors 'none'",
    "require-trusted-types-for 'script'",
))
"""The Content-Security-Policy of every answer, the page's included."""

REPORT_FILE_CSP = "default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'; " \
                  "frame-ancestors 'none'; sandbox"
"""A report file opened on its own (an SVG figure, the markdown): nothing of it runs; the
sandbox gives it an origin of its own, so even a crafted SVG cannot read the page's API."""

SECURITY_HEADERS: dict[str, str] = {
    "Content-Security-Policy": PAGE_CSP,
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Resource-Policy": "same-origin",
}
API_PREFIX = "/api/"
API_CACHE_CONTROL = "no-store"
"""The page's data are the building's and the runs': no cache keeps a copy."""


class SecurityHeadersMiddleware:
    """Pure ASGI middleware: adds :data:`SECURITY_HEADERS` to every HTTP answer (errors,
    static files and the guard's 401/413 included); a route's own CSP or Cache-Control
    wins. :func:`install_security_headers` puts it outside everything else."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        api = str(scope.get("path", "")).startswith(API_PREFIX)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in SECURITY_HEADERS.items():
                    headers.setdefault(name, value)
                if api:
                    headers.setdefault("Cache-Control", API_CACHE_CONTROL)
            await send(message)

        await self.app(scope, receive, send_with_headers)


def install_security_headers(app: Starlette) -> None:
    """Wrap the app's whole middleware stack, Starlette's ``ServerErrorMiddleware`` included.

    ``add_middleware`` would place it inside that outermost layer, so a 500 (which must never
    happen, but) would leave without the headers.
    """
    build = app.build_middleware_stack

    def build_with_headers() -> ASGIApp:
        return SecurityHeadersMiddleware(build())

    app.build_middleware_stack = build_with_headers  # type: ignore[method-assign]
