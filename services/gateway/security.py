"""Start-up security checks of the gateway (issue #12 item 6), each with a clear message.

* A gateway that writes into a building refuses to start without an API token (or with one
  shorter than ``gateway_min_token_chars``); with a token every request but ``/health`` needs
  one — reads too (the shared guard, ``shared.service.GuardMiddleware``, and each route's scope).
* A bind to anything but loopback needs TLS (``shared.tls.check_bind``, the rule of every
  service): ``EMS_TLS_CERT_FILE`` and ``EMS_TLS_KEY_FILE``, or their older gateway names
  ``EMS_GATEWAY_TLS_CERT_FILE`` / ``EMS_GATEWAY_TLS_KEY_FILE`` (which win when both are set),
  files that exist and load.
"""

from __future__ import annotations

from services.gateway.settings import GatewaySettings
from shared.errors import EmsError
from shared.tls import ServerTls, TlsConfigError, check_bind
from shared.tls import is_loopback as is_loopback


class GatewaySecurityError(RuntimeError):
    """The gateway refuses to start: the message says why and what to set."""


def check_startup(settings: GatewaySettings, host: str | None = None) -> None:
    """Raise :class:`GatewaySecurityError` when the gateway must not start so configured."""
    host = settings.gateway_host if host is None else host
    if not settings.gateway_read_only:
        try:
            token = settings.api_tokens().current()
        except EmsError as exc:   # EMS_API_TOKEN_FILE missing or not a token file
            raise GatewaySecurityError(exc.detail) from None
        if not token:
            raise GatewaySecurityError(
                "the gateway writes set-points into a building and refuses to start without an "
                "API token: set EMS_API_TOKEN or EMS_API_TOKEN_FILE (every client then sends "
                "it as a bearer token, for reads too), or EMS_GATEWAY_READ_ONLY=true for a "
                "gateway that only reads")
        if len(token) < settings.gateway_min_token_chars:
            raise GatewaySecurityError(
                f"EMS_API_TOKEN has {len(token)} characters; a gateway that writes "
                f"into a building needs at least {settings.gateway_min_token_chars} "
                f"(e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')")
    tls = server_tls(settings)
    try:
        check_bind("the gateway", host, tls, allow_plaintext=settings.allow_plaintext)
    except TlsConfigError as exc:
        raise GatewaySecurityError(str(exc)) from None


def server_tls(settings: GatewaySettings) -> ServerTls | None:
    """The gateway's TLS, checked to load; None when no certificate is set. The gateway's own
    names (``EMS_GATEWAY_TLS_*``, kept from before every service spoke TLS) win over
    ``EMS_TLS_*``."""
    gateway_names = (settings.gateway_tls_cert_file is not None
                     or settings.gateway_tls_key_file is not None)
    try:
        if gateway_names:
            return ServerTls.of(settings.gateway_tls_cert_file, settings.gateway_tls_key_file,
                                ca=settings.tls_ca_file,
                                require_client_cert=settings.tls_require_client_cert,
                                cert_var="EMS_GATEWAY_TLS_CERT_FILE",
                                key_var="EMS_GATEWAY_TLS_KEY_FILE")
        return settings.server_tls()
    except TlsConfigError as exc:
        raise GatewaySecurityError(str(exc)) from None

