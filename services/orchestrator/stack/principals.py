"""The tokens ``ems up`` gives its services (issue 28): one each, with only the scopes it needs.

Every service of a stack gets the data directory's token store (``EMS_TOKEN_STORE_FILE``: whom
to accept) and a token file of its own (``EMS_CLIENT_TOKEN_FILE``: what to send). The API
token (``ems-token.json``) stays accepted everywhere as ``admin`` for the operator and the
commands; a service no longer sends it.
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path

from shared.auth import TOKEN_STORE_NAME, Scope, TokenStore, create_token, ensure_store
from shared.errors import InvalidInput
from shared.tokens import TokenFileBody, read_token_file, write_private_json

SERVICE_TOKENS_DIR = ".ems-service-tokens"
"""Where a stack keeps each service's own token file (mode 0600, in the data directory)."""
ENV_TOKEN_STORE_FILE = "EMS_TOKEN_STORE_FILE"
ENV_CLIENT_TOKEN_FILE = "EMS_CLIENT_TOKEN_FILE"

SERVICE_SCOPES: dict[str, tuple[Scope, ...]] = {
    # Every service sends its request audit trail to the datastore (audit: append only).
    # the controller: simulations and set-points on the twin/gateway, its cycle records in the
    # datastore (control); reads the estimator and the datastore (implied by control)
    "controller": (Scope.CONTROL, Scope.AUDIT),
    # the estimator reads training data from the datastore
    "estimator": (Scope.READ, Scope.AUDIT),
    # the operator's page only reads
    "ui": (Scope.READ, Scope.AUDIT),
    # the datastore writes its own trail into its database and calls no one; the twin calls
    # no one but the trail
    "datastore": (Scope.READ,),
    "twin": (Scope.READ, Scope.AUDIT),
}
RUNNER = "runner"
"""Not a service: the token ``ems run`` and ``ems study`` use against the stack ``ems up``
started (``svc-runner``), not the admin token."""
RUNNER_SCOPES: tuple[Scope, ...] = (Scope.CONTROL, Scope.TRAIN)
"""What a run does (``runner.py``, ``study.py``): create, start and finish runs in the
datastore, create, drive, snapshot and delete twin simulations, the controller's cycles
(control); train estimator versions and move aliases (train); reads (implied)."""
SERVICE_SCOPES[RUNNER] = RUNNER_SCOPES


def principal_name(service: str) -> str:
    return f"svc-{service}"


def runner_token_file(data_dir: Path) -> Path | None:
    """The runner's token file of the stack in ``data_dir`` (None: the stack issued none)."""
    path = data_dir / SERVICE_TOKENS_DIR / f"{RUNNER}.json"
    return path if path.is_file() else None


def issue_service_tokens(data_dir: Path, services: Iterable[str],
                         now: datetime | None = None) -> dict[str, dict[str, str]]:
    """Each service's token and the ``EMS_*`` variables that hand it over: {service: env}.

    A service's token is kept while the store still accepts it with the scopes it should have
    (a stack taken over keeps talking); else (revoked, scopes changed, first start) a new one
    replaces it.
    """
    now = now or datetime.now(UTC)
    store = data_dir / TOKEN_STORE_NAME
    ensure_store(store)
    folder = data_dir / SERVICE_TOKENS_DIR
    folder.mkdir(mode=0o700, exist_ok=True)
    accepted = TokenStore(store)
    out: dict[str, dict[str, str]] = {}
    for service in services:
        scopes = SERVICE_SCOPES.get(service, (Scope.READ,))
        path = folder / f"{service}.json"
        if not _still_good(accepted, path, principal_name(service), scopes, now):
            token, _ = create_token(store, principal_name(service), scopes, now=now,
                                    replace=True)
            write_private_json(path, TokenFileBody(current=token, issued_utc=now))
        out[service] = {ENV_TOKEN_STORE_FILE: str(store), ENV_CLIENT_TOKEN_FILE: str(path)}
    return out


def _still_good(store: TokenStore, path: Path, name: str, scopes: tuple[Scope, ...],
                now: datetime) -> bool:
    try:
        token = read_token_file(path).current
    except InvalidInput:
        return False
    principal, _ = store.lookup(token, now)
    return principal is not None and principal.name == name and \
        principal.scopes == frozenset(scopes)
