"""``ems serve gateway``: the gateway in the foreground (uvicorn), TLS when configured.

The start-up checks (:mod:`services.gateway.security`, the mapping file) run before uvicorn
starts; a refusal prints its message and exits with status 2.
"""

from __future__ import annotations

import sys

from services.gateway.security import GatewaySecurityError, server_tls
from services.gateway.settings import GatewaySettings
from shared.auth import check_anonymous_reads
from shared.errors import EmsError
from shared.fieldmap.mapping import MappingError

EXIT_REFUSED = 2


def serve_gateway(host: str | None = None, port: int | None = None, log_level: str = "info",
                  access_log: bool = False, settings: GatewaySettings | None = None) -> int:
    """Run the gateway bound to ``host:port`` (default ``EMS_GATEWAY_HOST``,
    ``EMS_GATEWAY_PORT``) until stopped; the exit status."""
    import uvicorn

    from services.gateway.app import create_app

    try:
        settings = settings or GatewaySettings()
    except ValueError as exc:   # a secret given twice or unreadable, an invalid setting
        print(f"error: the gateway does not start: {' '.join(str(exc).split())}",
              file=sys.stderr)
        return EXIT_REFUSED
    update: dict[str, object] = {}
    if host is not None:
        update["gateway_host"] = host
    if port is not None:
        update["gateway_port"] = port
    settings = settings.model_copy(update=update)
    try:
        app = create_app(settings)
        tls = server_tls(settings)      # refuses a plaintext bind beyond loopback first
        check_anonymous_reads(settings.allow_anonymous_reads, settings.gateway_host)
    except (GatewaySecurityError, MappingError, EmsError) as exc:
        print(f"error: the gateway does not start: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    uvicorn.run(app, host=settings.gateway_host, port=settings.gateway_port,
                log_level=log_level, access_log=access_log,
                **({} if tls is None else tls.uvicorn_kwargs()))
    return 0
