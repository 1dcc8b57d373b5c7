"""Start-up security checks of the gateway (issue #12 item 6), each with a clear message.

* A gateway that writes into a building refuses to start without an API token (or with one
  shorter than ``gateway_min_token_chars``); with a token every request but ``/health`` needs
  one — reads too (the shared guard, ``shared.service.GuardMiddleware``, and each route's scope).
* A bind to anything but loopback needs TLS: certificate and key files that exist.
"""

from __future__ import annotations

import ipaddress
import ssl
from pathlib import Path

from services.gateway.settings import GatewaySettings


class GatewaySecurityError(RuntimeError):
    """The gateway refuses to start: the message says why and what to set."""


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_startup(settings: GatewaySettings, host: str | None = None) -> None:
    """Raise :class:`GatewaySecurityError` when the gateway must not start so configured."""
    host = settings.gateway_host if host is None else host
    if not settings.gateway_read_only:
        if not settings.api_token:
            raise GatewaySecurityError(
                "the gateway writes set-points into a building and refuses to start without an "
                "API token: set EMS_API_TOKEN (every client then sends it as a bearer token, "
                "for reads too), or EMS_GATEWAY_READ_ONLY=true for a gateway that only reads")
        if len(settings.api_token) < settings.gateway_min_token_chars:
            raise GatewaySecurityError(
                f"EMS_API_TOKEN has {len(settings.api_token)} characters; a gateway that writes "
                f"into a building needs at least {settings.gateway_min_token_chars} "
                f"(e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')")
    tls = tls_files(settings)
    if not is_loopback(host) and tls is None:
        raise GatewaySecurityError(
            f"the gateway refuses to bind {host} (not loopback) without TLS: set "
            f"EMS_GATEWAY_TLS_CERT_FILE and EMS_GATEWAY_TLS_KEY_FILE (PEM), or bind 127.0.0.1")


def tls_files(settings: GatewaySettings) -> tuple[Path, Path] | None:
    """The TLS certificate and key, checked to load; None when neither is set."""
    cert, key = settings.gateway_tls_cert_file, settings.gateway_tls_key_file
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise GatewaySecurityError("TLS needs both EMS_GATEWAY_TLS_CERT_FILE and "
                                   "EMS_GATEWAY_TLS_KEY_FILE")
    for name, path in (("EMS_GATEWAY_TLS_CERT_FILE", cert), ("EMS_GATEWAY_TLS_KEY_FILE", key)):
        if not path.is_file():
            raise GatewaySecurityError(f"{name}={path}: no such file")
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(str(cert), str(key))
    except (ssl.SSLError, OSError) as exc:
        raise GatewaySecurityError(f"the TLS certificate {cert} and key {key} do not load: "
                                   f"{exc}") from None
    return cert, key
