"""The page's login sessions (issue 28): bound to the token, revocable one by one.

A session cookie is ``v1.<session id>.<expiry>.<HMAC-SHA256(token, context|id|expiry)>``:

* **Bound to the token.** The MAC is keyed with the API token the login presented; every
  request checks it against the token(s) the ui accepts *now* (:func:`accepted_tokens`), so a
  session dies the moment its token is no longer accepted (rotated, revoked) — there is no
  second secret that could outlive it. The cookie never holds the token.
* **Revocable alone.** A login also records the session in :class:`SessionStore`, a small
  SQLite file in the data directory (``ui-sessions.sqlite3``) that every ui worker process
  opens; a request needs its session to be listed there, and logout deletes it. An allowlist,
  not a list of revoked ids: a lost or deleted file ends every session (fails closed) rather
  than bringing revoked ones back. The file holds SHA-256 digests of session ids, not ids.

An HMAC over an epoch (one counter for all sessions) would need no file but could only end
every session at once; the store is what lets a logout end exactly one, in every worker.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import sqlite3
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from shared.errors import Unavailable
from shared.tokens import TokenSource

SESSION_COOKIE = "ems_ui_session"
SESSION_VERSION = "v1"
SESSION_CONTEXT = b"resems-ui-session|v1|"
"""Domain separation: this MAC is never valid for another use of the token."""
SESSION_ID_BYTES = 16
"""128 random bits per session id."""
STORE_FILE = "ui-sessions.sqlite3"
STORE_BUSY_TIMEOUT_S = 10.0
"""How long a worker waits for another's write to the store [s] (writes take microseconds)."""


def accepted_tokens(tokens: TokenSource) -> tuple[str, ...]:
    """The API token(s) the ui accepts now: what a session's MAC is checked against — the
    app's token source, which the shared bearer guard checks with too (after `ems token
    rotate`, the old token as well during its grace period)."""
    return tuple(tokens.accepted()) if tokens.enabled else ()


@dataclass(frozen=True)
class Session:
    session_id: str
    expires_s: int
    """Unix time [s] after which the cookie is refused."""


def _mac(token: str, session_id: str, expires_s: int) -> str:
    msg = SESSION_CONTEXT + f"{session_id}|{expires_s}".encode()
    return hmac.new(token.encode(), msg, hashlib.sha256).hexdigest()


def new_session(expires_s: int) -> Session:
    return Session(secrets.token_hex(SESSION_ID_BYTES), expires_s)


def session_value(token: str, session: Session) -> str:
    """The cookie value of ``session`` created with ``token``."""
    return (f"{SESSION_VERSION}.{session.session_id}.{session.expires_s}."
            f"{_mac(token, session.session_id, session.expires_s)}")


def parse_session(value: str, tokens: Sequence[str], now_s: float) -> Session | None:
    """The session a cookie value proves against one of ``tokens``, unexpired; else None."""
    parts = value.split(".")
    if len(parts) != 4 or parts[0] != SESSION_VERSION:
        return None
    _, sid, expiry, mac = parts
    if (len(sid) != 2 * SESSION_ID_BYTES or not all(c in "0123456789abcdef" for c in sid)
            or not expiry.isdigit() or len(expiry) > 12 or int(expiry) < now_s):
        return None
    # every accepted token is tried (no early exit), each compared in constant time
    ok = False
    for token in tokens:
        ok |= hmac.compare_digest(mac.encode(), _mac(token, sid, int(expiry)).encode())
    return Session(sid, int(expiry)) if ok else None


def _digest(session_id: str) -> str:
    return hashlib.sha256(session_id.encode()).hexdigest()


class SessionStore:
    """The sessions that are logged in, in a SQLite file every ui worker shares.

    Each call opens its own connection (a worker's request threads share nothing); SQLite's
    file locking orders the writes of several workers.
    """

    def __init__(self, path: Path) -> None:
        self.path = path

    @classmethod
    def in_data_dir(cls, data_dir: Path) -> SessionStore:
        return cls(data_dir / STORE_FILE)

    @contextmanager
    def _db(self, *, create: bool) -> Iterator[sqlite3.Connection | None]:
        try:
            if not self.path.exists():
                if not create:
                    yield None     # no store yet: no session was ever recorded
                    return
                self.path.parent.mkdir(parents=True, exist_ok=True)
                # 0600 before SQLite writes to it: digests only, but nobody else's business
                os.close(os.open(self.path, os.O_CREAT | os.O_WRONLY | os.O_CLOEXEC, 0o600))
            con = sqlite3.connect(self.path, timeout=STORE_BUSY_TIMEOUT_S,
                                  isolation_level=None)
            try:
                con.execute("CREATE TABLE IF NOT EXISTS sessions ("
                            "id_sha256 TEXT PRIMARY KEY, expires_s INTEGER NOT NULL)")
                yield con
            finally:
                con.close()
        except (sqlite3.Error, OSError) as exc:
            raise Unavailable(f"the ui's session store cannot be used: {type(exc).__name__}",
                              ) from exc

    def add(self, session: Session, now_s: float) -> None:
        """Record a new login; forget the expired ones while at it."""
        with self._db(create=True) as con:
            assert con is not None
            con.execute("DELETE FROM sessions WHERE expires_s < ?", (int(now_s),))
            con.execute("INSERT OR REPLACE INTO sessions VALUES (?, ?)",
                        (_digest(session.session_id), session.expires_s))

    def is_active(self, session: Session) -> bool:
        with self._db(create=False) as con:
            if con is None:
                return False
            row = con.execute("SELECT 1 FROM sessions WHERE id_sha256 = ?",
                              (_digest(session.session_id),)).fetchone()
            return row is not None

    def revoke(self, session: Session) -> bool:
        """End one session in every worker; True when it was logged in."""
        with self._db(create=False) as con:
            if con is None:
                return False
            cur = con.execute("DELETE FROM sessions WHERE id_sha256 = ?",
                              (_digest(session.session_id),))
            return cur.rowcount > 0
