"""Principals and scopes (issue 28): named tokens, what each may do, and who asked.

A *principal* is a named token with *scopes*:

* ``read`` — every GET/HEAD (and the POSTs that only compute: predict, solve, training data)
* ``operate`` — what an operator does to a running EMS (hold/release, acknowledge alarms)
* ``control`` — what the control loop needs: simulations, set-points, cycles, run records
* ``train`` — estimator writes: train a version, move an alias
* ``admin`` — everything, and what cannot be undone: delete a model version
* ``audit`` — append request audit records (``POST /audit/requests``) and nothing else: what
  every service's own token holds so that its audit trail reaches the datastore

Every scope but ``admin`` and ``audit`` implies ``read`` (an audit writer reads nothing);
``admin`` implies every scope. A route states
the scope it needs as data next to itself, ``dependencies=[Requires(Scope.TRAIN)]``; FastAPI
puts it in the OpenAPI document as the operation's security requirement
(``{"bearerAuth": ["train"]}``).

**The token store** (``<data_dir>/ems-tokens.json``, mode 0600) holds, per token, its name,
scopes, expiry, revocation and HMAC-SHA256 of the token under a server key kept in a file of
its own (``ems-tokens.key``, 0600): the store alone, e.g. in a backup, does not give a token
away, and a token is compared as a digest in constant time. ``ems token create`` prints a
token once; nobody can print it again. Every service stats the store before a request and
reads it again when it changed (as :class:`shared.tokens.TokenFile` does), so
``ems token revoke`` takes effect at the next request in every running service.

**Compatibility.** The single API token (``EMS_API_TOKEN``, or the current token of
``ems-token.json`` with its rotation and grace period) is the principal ``api-token`` with
scope ``admin``.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import logging
import os
import re
import secrets
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Literal

from fastapi import Depends, Request, Security
from fastapi.params import Depends as DependsParam
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer, SecurityScopes
from pydantic import AwareDatetime, BaseModel, Field, ValidationError

from shared.errors import Conflict, EmsError, ErrorCode, InvalidInput, NotFound
from shared.tokens import (
    BEARER,
    ReloadingFile,
    TokenSource,
    file_lock,
    new_token,
    write_private_json,
)

log = logging.getLogger("resems.auth")

TOKEN_STORE_NAME = "ems-tokens.json"
KEY_SUFFIX = ".key"
"""The store's HMAC key lives beside it: ``ems-tokens.json`` → ``ems-tokens.json.key``."""
KEY_BYTES = 32
TOKEN_PREFIX = "ems_"
"""Named tokens start with it, so a leaked one is recognizable (secret scanners)."""
LEGACY_PRINCIPAL = "api-token"
"""The name the single API token (EMS_API_TOKEN / ems-token.json) acts under."""
NAME_PATTERN = r"^[a-z0-9][a-z0-9_.-]{0,62}$"
FAILED_AUTH_LOG_INTERVAL_S = 60.0
"""At most one log line per this interval [s] and service about failed authentications."""


class Scope(StrEnum):
    READ = "read"
    OPERATE = "operate"
    CONTROL = "control"
    TRAIN = "train"
    ADMIN = "admin"
    AUDIT = "audit"


ALL_SCOPES = frozenset(Scope)
NOT_IMPLYING_READ = frozenset({Scope.AUDIT})
"""Scopes that grant only themselves: a token holding just ``audit`` cannot read."""


def effective_scopes(held: Iterable[Scope]) -> frozenset[Scope]:
    """What ``held`` grants: every scope but ``audit`` implies read, admin implies all."""
    held = frozenset(held)
    if Scope.ADMIN in held:
        return ALL_SCOPES
    return held | {Scope.READ} if held - NOT_IMPLYING_READ else held


def parse_scopes(text: str) -> list[Scope]:
    """``"read,operate"`` → scopes; :class:`InvalidInput` naming an unknown one."""
    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise InvalidInput(f"no scope given; scopes: {', '.join(Scope)}")
    out = []
    for name in names:
        try:
            out.append(Scope(name))
        except ValueError:
            raise InvalidInput(f"unknown scope {name!r}; scopes: {', '.join(Scope)}") from None
    return sorted(set(out), key=list(Scope).index)


def parse_duration(text: str) -> timedelta:
    """``30d``, ``12h``, ``90m`` → a positive duration."""
    m = re.fullmatch(r"\s*(\d+)\s*([dhm])\s*", text)
    if not m or int(m.group(1)) == 0:
        raise InvalidInput(f"{text!r} is not a duration like 30d, 12h or 90m")
    unit = {"d": "days", "h": "hours", "m": "minutes"}[m.group(2)]
    return timedelta(**{unit: int(m.group(1))})


@dataclass(frozen=True)
class Principal:
    """Who a request acts for, and what it may do."""

    name: str
    scopes: frozenset[Scope]

    def grants(self, needed: Scope) -> bool:
        return needed in effective_scopes(self.scopes)


OPEN = Principal("anonymous", ALL_SCOPES)
"""Without any token configured the API is open (a development setup), as before issue 28."""
ANONYMOUS_READER = Principal("anonymous", frozenset({Scope.READ}))
"""A read under EMS_ALLOW_ANONYMOUS_READS (loopback only)."""


# --- the store -----------------------------------------------------------------------------


class StoredToken(BaseModel):
    """One named token as the store keeps it: never the token itself."""

    name: str = Field(pattern=NAME_PATTERN, description="the principal's name")
    scopes: list[Scope] = Field(min_length=1)
    hmac_sha256: str = Field(pattern=r"^[0-9a-f]{64}$",
                             description="HMAC-SHA256 of the token under the store's key")
    created_utc: AwareDatetime
    expires_utc: AwareDatetime | None = None
    revoked_utc: AwareDatetime | None = None


class TokenStoreBody(BaseModel):
    version: Literal[1] = 1
    tokens: list[StoredToken] = Field(default_factory=list)


def key_path(store: Path) -> Path:
    return store.with_name(store.name + KEY_SUFFIX)


def _digest(key: bytes, token: str) -> str:
    return hmac.new(key, token.encode(), hashlib.sha256).hexdigest()


def _check_private(path: Path) -> None:
    mode = path.stat().st_mode & 0o777
    if mode & 0o077:
        raise Conflict(f"{path} is readable by others (mode {mode:o}): `chmod 600 {path}`")


def _read_key(store: Path) -> bytes:
    path = key_path(store)
    try:
        _check_private(path)
        key = bytes.fromhex(path.read_text().strip())
    except FileNotFoundError:
        raise InvalidInput(f"no token store key at {path}") from None
    except (OSError, ValueError) as exc:
        raise InvalidInput(f"cannot read the token store key {path}: {exc}") from None
    if len(key) < KEY_BYTES:
        raise InvalidInput(f"the token store key {path} is too short")
    return key


def read_store(path: Path) -> TokenStoreBody:
    try:
        return TokenStoreBody.model_validate_json(path.read_bytes())
    except FileNotFoundError:
        raise InvalidInput(f"no token store at {path}") from None
    except OSError as exc:
        raise InvalidInput(f"cannot read the token store {path}: {exc}") from None
    except ValidationError as exc:
        raise InvalidInput(f"the token store {path} is malformed: "
                           f"{exc.errors()[0]['msg']} at {exc.errors()[0]['loc']}") from None


def ensure_store(path: Path) -> None:
    """Create an empty store and its key (both 0600) when missing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with file_lock(path):
        kp = key_path(path)
        if not kp.exists():
            fd = os.open(kp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as fh:
                fh.write(secrets.token_hex(KEY_BYTES))
        if not path.exists():
            write_private_json(path, TokenStoreBody())


def create_token(path: Path, name: str, scopes: Iterable[Scope], *,
                 expires_in: timedelta | None = None, now: datetime | None = None,
                 replace: bool = False) -> tuple[str, StoredToken]:
    """A new named token: the token (to print once) and what the store keeps of it.

    A live token of the same name is a :class:`Conflict` unless ``replace`` (``ems up``
    re-issuing its service tokens); a revoked or expired one is replaced.
    """
    now = now or datetime.now(UTC)
    ensure_store(path)
    token = TOKEN_PREFIX + new_token()
    with file_lock(path):
        _check_private(path)
        key, body = _read_key(path), read_store(path)
        old = next((t for t in body.tokens if t.name == name), None)
        if old is not None and not replace and token_state(old, now) == "ok":
            raise Conflict(f"a token named {name!r} exists: `ems token revoke {name}` first")
        entry = StoredToken(name=name, scopes=sorted(set(scopes), key=list(Scope).index),
                            hmac_sha256=_digest(key, token), created_utc=now,
                            expires_utc=now + expires_in if expires_in else None)
        body = TokenStoreBody(tokens=[*(t for t in body.tokens if t.name != name), entry])
        write_private_json(path, body)
    return token, entry


def revoke_token(path: Path, name: str, *, now: datetime | None = None) -> StoredToken:
    """Mark ``name`` revoked; every service refuses it at its next request."""
    now = now or datetime.now(UTC)
    with file_lock(path):
        _check_private(path)
        body = read_store(path)
        entry = next((t for t in body.tokens if t.name == name), None)
        if entry is None:
            raise NotFound(f"no token named {name!r}")
        if entry.revoked_utc is None:
            entry = entry.model_copy(update={"revoked_utc": now})
            body = TokenStoreBody(tokens=[entry if t.name == name else t for t in body.tokens])
            write_private_json(path, body)
        return entry


def token_state(entry: StoredToken, now: datetime) -> str:
    """``ok``, ``expired`` or ``revoked``."""
    if entry.revoked_utc is not None:
        return "revoked"
    if entry.expires_utc is not None and entry.expires_utc <= now:
        return "expired"
    return "ok"


class TokenStore:
    """The store as a service reads it: again whenever its stat changed."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._key = _read_key(self.path)          # no key, no start
        self._file = ReloadingFile(self.path, read_store, "token store")

    def body(self) -> TokenStoreBody:
        return self._file.get()

    def digest(self, token: str) -> str:
        """The store's HMAC of ``token`` (what the ui keys a named token's sessions with)."""
        return _digest(self._key, token)

    def lookup(self, token: str, now: datetime) -> tuple[Principal | None, str]:
        """The principal of ``token`` and ``"ok"``, or None and why (unknown, expired, revoked)."""
        digest = _digest(self._key, token).encode()
        found: StoredToken | None = None
        for entry in self.body().tokens:   # no early exit: the time does not tell which
            if hmac.compare_digest(digest, entry.hmac_sha256.encode()):
                found = entry
        if found is None:
            return None, "unknown"
        state = token_state(found, now)
        return (Principal(found.name, frozenset(found.scopes)) if state == "ok" else None), state


# --- the authenticator of a service --------------------------------------------------------


class Authenticator:
    """Who an ``Authorization`` header is: the legacy admin token or a named one."""

    def __init__(self, legacy: TokenSource, store: TokenStore | None = None, *,
                 allow_anonymous_reads: bool = False) -> None:
        self.legacy = legacy
        self.store = store
        self.allow_anonymous_reads = allow_anonymous_reads
        self.failures = 0
        self._failures_logged = 0
        self._last_log_s = -FAILED_AUTH_LOG_INTERVAL_S
        self._count_lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        return self.legacy.enabled or self.store is not None

    def authenticate(self, authorization: str, now: datetime | None = None
                     ) -> tuple[Principal | None, str]:
        """The principal and ``"ok"``, or None and ``missing``/``unknown``/``expired``/``revoked``."""
        if not authorization:
            return None, "missing"
        if not authorization.startswith(BEARER):
            return None, "unknown"
        token = authorization[len(BEARER):]
        if self.legacy.enabled and self.legacy.accepts(token):
            return Principal(LEGACY_PRINCIPAL, frozenset({Scope.ADMIN})), "ok"
        if self.store is not None:
            return self.store.lookup(token, now or datetime.now(UTC))
        return None, "unknown"

    def failed(self, service: str, reason: str, path: str) -> None:
        """Count a refused credential; log at most one line per interval (never the token)."""
        with self._count_lock:
            self.failures += 1
            now_s = time.monotonic()
            if now_s - self._last_log_s < FAILED_AUTH_LOG_INTERVAL_S:
                return
            new, self._failures_logged = self.failures - self._failures_logged, self.failures
            self._last_log_s = now_s
        log.warning("%s: %d failed authentication(s) since the last report (latest: %s token "
                    "on %s)", service, new, reason, path)


def check_anonymous_reads(allow: bool, host: str) -> None:
    """Anonymous reads are for a loopback bind only: refuse to serve them beyond it."""
    if not allow:
        return
    loopback = host in ("localhost", "localhost.localdomain")
    if not loopback:
        try:
            loopback = ipaddress.ip_address(host.strip("[]")).is_loopback
        except ValueError:
            loopback = False
    if not loopback:
        raise Conflict(f"EMS_ALLOW_ANONYMOUS_READS=true is for a loopback bind only; this "
                       f"service would bind {host}: unset it or bind 127.0.0.1")


# --- the route side ------------------------------------------------------------------------

BEARER_SCHEME = "bearerAuth"
_bearer = HTTPBearer(
    scheme_name=BEARER_SCHEME, auto_error=False,
    description="a named token (`ems token create NAME --scope …`) or the stack's API token "
    "(scope admin). An operation's security requirement lists the scope it needs; every "
    "scope implies `read`, `admin` implies all.")


def _principal(request: Request, needed: SecurityScopes,
               _credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
               ) -> Principal:
    # ``_credentials``: the dependency on the bearer scheme puts the scope into the
    # operation's OpenAPI security requirement; the guard has already read the header.
    principal: Principal | None = getattr(request.state, "principal", None)
    if principal is None:
        # a path the app authenticates itself (the ui's session cookie)
        hook = getattr(request.app.state, "session_principal", None)
        principal = hook(request) if hook is not None else None
        if principal is not None:
            request.state.principal = principal     # the audit trail names it
    if principal is None:
        raise EmsError("this request needs a bearer token (or a session)",
                       code=ErrorCode.UNAUTHORIZED)
    missing = [s for s in needed.scopes if not principal.grants(Scope(s))]
    if missing:
        raise EmsError(f"the token {principal.name!r} lacks the scope {missing[0]!r} this "
                       "operation needs", code=ErrorCode.FORBIDDEN, scope=missing[0])
    return principal


def Requires(scope: Scope) -> DependsParam:
    """The scope a route needs: ``dependencies=[Requires(Scope.TRAIN)]``."""
    return Security(_principal, scopes=[scope.value])


def declared_scope(operation: dict) -> str | None:
    """The scope an OpenAPI operation declares (None: none)."""
    for requirement in operation.get("security", []):
        if requirement.get(BEARER_SCHEME):
            return str(requirement[BEARER_SCHEME][0])
    return None
