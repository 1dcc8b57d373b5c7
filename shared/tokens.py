"""The API token: one fixed token, or a token file that rotation rewrites (issue 26).

``EMS_API_TOKEN`` gives one token that stays the same while a process runs.
``EMS_API_TOKEN_FILE`` names a JSON file (mode 0600, written by the orchestrator only: ``ems
up``, ``ems token rotate``) with the current token and the tokens rotated out, each with the
instant until which it is still accepted (the grace period). ``ems up`` keeps the file in the
data directory and hands its path, never the token, to every service, so the token survives a
restart of anything and is the same for every ``ems up`` of the directory.

Every reader — a service checking a request, a client adding its ``Authorization`` header —
stats the file before each use and reads it again when its inode, size or mtime changed: a
rotation reaches every running service at its next request, with no restart (the twin keeps
its simulations in memory) and no message that could be lost. The file is replaced atomically
(``os.replace``), so a reader sees the old or the new content whole; the grace period is in
the file itself, so every service stops accepting an old token at the same instant. A reader
that cannot read the file for a moment (deleted, unreadable) keeps what it read last: a
service neither opens its writes nor locks everyone out because of it. Without a readable file
at its start it refuses to start.

**A plain-text token file.** ``EMS_API_TOKEN_FILE`` may also name a file that holds just the
token (the Docker and Kubernetes secrets convention, ``/run/secrets/ems_api_token``): its
whole content, one trailing line end stripped, is the one current token, with no grace
period; a file whose first non-blank character is ``{`` is a JSON token file. Such a file is
read again when it changes like the JSON one (replace it by moving a new file into place, as
Kubernetes updates a mounted secret: a rewrite in place that keeps the size within one tick of
the file clock is seen only at the next change), but nothing here rewrites it: ``ems token
rotate`` rotates the JSON file of ``ems up`` only, and a plain-text file given to ``ems up``
sets that file's token as ``EMS_API_TOKEN`` would.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import logging
import os
import secrets
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Generic, Literal, Protocol, TypeVar

from pydantic import AwareDatetime, BaseModel, Field, ValidationError

from shared.errors import Conflict, InvalidInput

log = logging.getLogger("resems.tokens")

TOKEN_BYTES = 32
"""Random bytes of a generated token (43 URL-safe characters)."""
MIN_TOKEN_CHARS = 16
"""The shortest token a token file may hold (a user's own ``EMS_API_TOKEN`` included)."""
RETIRED_KEPT = 50
"""How many hashes of rotated-out tokens a token file remembers (see ``retired_sha256``)."""
BEARER = "Bearer "


def new_token() -> str:
    """A fresh random token (``secrets.token_urlsafe``)."""
    return secrets.token_urlsafe(TOKEN_BYTES)


def _sha256(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


# --- the file ------------------------------------------------------------------------------


class GraceToken(BaseModel):
    """A rotated-out token, still accepted until ``valid_until_utc``."""

    token: str = Field(min_length=MIN_TOKEN_CHARS)
    valid_until_utc: AwareDatetime


class TokenFileBody(BaseModel):
    """What a token file holds."""

    version: Literal[1] = 1
    current: str = Field(min_length=MIN_TOKEN_CHARS, description="the token clients send")
    issued_utc: AwareDatetime = Field(description="when ``current`` became the token")
    previous: list[GraceToken] = Field(
        default_factory=list, description="rotated-out tokens within their grace period")
    retired_sha256: list[str] = Field(
        default_factory=list,
        description="SHA-256 of tokens rotated out (newest last), so an old token given again "
        "as EMS_API_TOKEN is recognized instead of silently undoing a rotation")

    def accepted(self, now: datetime) -> list[str]:
        """The current token and the rotated-out ones whose grace has not ended at ``now``."""
        return [self.current, *(p.token for p in self.previous if p.valid_until_utc > now)]

    def retired(self, token: str) -> bool:
        return token != self.current and (
            _sha256(token) in self.retired_sha256 or any(p.token == token for p in self.previous))

    def rotated(self, new: str, grace_s: float, now: datetime) -> TokenFileBody:
        """This file with ``new`` as the token; the old one accepted ``grace_s`` longer."""
        until = now + timedelta(seconds=grace_s)
        previous = [p for p in self.previous if p.valid_until_utc > now and p.token != new]
        if grace_s > 0:
            previous.append(GraceToken(token=self.current, valid_until_utc=until))
        retired = [h for h in self.retired_sha256 if h != _sha256(new)]
        retired = [*retired, _sha256(self.current)][-RETIRED_KEPT:]
        return TokenFileBody(current=new, issued_utc=now, previous=previous,
                             retired_sha256=retired)


def without_line_end(text: str) -> str:
    """``text`` without one trailing line end (``\n`` or ``\r\n``), as ``echo`` and most
    editors end the one line of a secret file."""
    return text.removesuffix("\n").removesuffix("\r")


def _is_json(data: bytes) -> bool:
    # a JSON token file is an object; a token (token_urlsafe's alphabet) never starts with "{"
    return data.lstrip()[:1] == b"{"


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise InvalidInput(f"no token file at {path}") from None
    except OSError as exc:
        raise InvalidInput(f"cannot read the token file {path}: {exc.strerror or exc}") from None


def _json_body(path: Path, data: bytes) -> TokenFileBody:
    try:
        return TokenFileBody.model_validate_json(data)
    except ValidationError as exc:
        raise InvalidInput(f"the token file {path} is malformed: "
                           f"{exc.errors()[0]['msg']} at {exc.errors()[0]['loc']}") from None


def _plain_body(path: Path, data: bytes) -> TokenFileBody:
    """A plain-text token file as a body: its one token, issued when the file was written."""
    try:
        token = without_line_end(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise InvalidInput(f"the token file {path} is neither JSON nor UTF-8 text") from None
    if not token:
        raise InvalidInput(f"the token file {path} is empty")
    # a bearer header carries the token as it is: a space or a second line could never match
    if any(c.isspace() or not c.isprintable() for c in token):
        raise InvalidInput(f"the token file {path} is not one token: a plain-text token file "
                           "holds one line without spaces")
    if len(token) < MIN_TOKEN_CHARS:
        raise InvalidInput(f"the token in {path} has {len(token)} characters; a token file's "
                           f"needs at least {MIN_TOKEN_CHARS}")
    issued = datetime.fromtimestamp(path.stat().st_mtime, UTC)
    return TokenFileBody(current=token, issued_utc=issued)


def read_token_file(path: Path) -> TokenFileBody:
    """The JSON token file at ``path`` (what ``ems up`` writes and ``ems token rotate``
    rotates); :class:`InvalidInput` when it is missing, malformed or plain text."""
    data = _read_bytes(path)
    if not _is_json(data):
        raise InvalidInput(f"the token file {path} is plain text (one fixed token), not the "
                           "JSON token file of `ems up`: change its token by replacing its "
                           "content")
    return _json_body(path, data)


def read_tokens(path: Path) -> TokenFileBody:
    """What a reader accepts from the token file at ``path``: a JSON token file, or a
    plain-text one (its one token, see the module doc); :class:`InvalidInput` otherwise."""
    data = _read_bytes(path)
    return _json_body(path, data) if _is_json(data) else _plain_body(path, data)


def plain_token(path: Path) -> str | None:
    """The token of a plain-text token file at ``path``; None when there is no file there or
    it is a JSON one. :class:`InvalidInput` when it is unreadable or not one token."""
    if not path.exists():
        return None
    data = _read_bytes(path)
    return None if _is_json(data) else _plain_body(path, data).current


def write_token_file(path: Path, body: TokenFileBody) -> None:
    """Replace the token file atomically; the new file has mode 0600 from its creation."""
    write_private_json(path, body)


def write_private_json(path: Path, body: BaseModel) -> None:
    """Replace a private JSON file (a token file, the token store) atomically, mode 0600."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:   # mkstemp: O_EXCL, mode 0600
            fh.write(body.model_dump_json(indent=2))
            fh.flush()
            os.fsync(fh.fileno())
        # Readers notice a change by (inode, size, mtime); a freed inode may come back and the
        # file clock is coarse (a few ms), so the mtime is made to move on every write.
        with contextlib.suppress(FileNotFoundError):
            before_ns = os.stat(path).st_mtime_ns
            now_ns = max(time.time_ns(), before_ns + 1)
            os.utime(tmp, ns=(now_ns, now_ns))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_private(path: Path) -> None:
    """Refuse a token file others may read (it may have leaked: rotate it)."""
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise Conflict(f"the token file {path} is readable by others (mode {mode:o}): "
                       f"`chmod 600 {path}`, then `ems token rotate`")


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """One writer at a time (``ems up`` and ``ems token rotate`` from two shells)."""
    lock = path.with_name(path.name + ".lock")
    with open(lock, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def ensure_token_file(path: Path, explicit: str | None, *, grace_s: float,
                      now: datetime | None = None,
                      given_as: str = "EMS_API_TOKEN") -> TokenFileBody:
    """The token file for a start: kept as it is, created when missing, or set to ``explicit``.

    ``explicit`` (the user's ``EMS_API_TOKEN``, or the token of a plain-text file: errors name
    it ``given_as``) becomes the token when it differs from the file's; the file's old one is
    then accepted ``grace_s`` longer, as after a rotation. A token rotated out before is
    refused (:class:`Conflict`): giving it again would undo the rotation without anyone
    noticing.
    """
    now = now or datetime.now(UTC)
    if explicit is not None and len(explicit) < MIN_TOKEN_CHARS:
        raise InvalidInput(f"{given_as} has {len(explicit)} characters; a stack's token "
                           f"needs at least {MIN_TOKEN_CHARS}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with file_lock(path):
        if not path.exists():
            body = TokenFileBody(current=explicit or new_token(), issued_utc=now)
            write_token_file(path, body)
            return body
        check_private(path)
        body = read_token_file(path)
        if explicit is None or explicit == body.current:
            return body
        if body.retired(explicit):
            raise Conflict(f"{given_as} holds a token that `ems token rotate` retired from "
                           f"{path}: unset it (the stack keeps its current token, `ems token "
                           "show` prints it) or set a new one")
        body = body.rotated(explicit, grace_s, now)
        write_token_file(path, body)
        return body


def rotate_token_file(path: Path, *, grace_s: float, now: datetime | None = None,
                      new: str | None = None) -> TokenFileBody:
    """A new current token; the old one stays accepted for ``grace_s`` [s]."""
    now = now or datetime.now(UTC)
    with file_lock(path):
        check_private(path)
        body = read_token_file(path).rotated(new or new_token(), grace_s, now)
        write_token_file(path, body)
        return body


# --- readers -------------------------------------------------------------------------------


class TokenSource(Protocol):
    """Where a process gets the token it sends and the tokens it accepts."""

    @property
    def enabled(self) -> bool:
        """Whether requests need a token at all."""
        ...

    def current(self) -> str | None:
        """The token to send (None: none)."""
        ...

    def accepted(self) -> list[str]:
        """Every token accepted now (the current one first; empty without auth)."""
        ...

    def accepts(self, token: str) -> bool:
        """Whether ``token`` is accepted now."""
        ...


def accepts_bearer(source: TokenSource, authorization: str) -> bool:
    """Whether an ``Authorization`` header carries a token ``source`` accepts."""
    if not authorization.startswith(BEARER):
        return False
    return source.accepts(authorization[len(BEARER):])


def _matches(given: str, accepted: list[str]) -> bool:
    # compare against every accepted token, without stopping at the first match
    hits = [secrets.compare_digest(given.encode(), t.encode()) for t in accepted]
    return bool(given) and any(hits)


@dataclass(frozen=True)
class StaticToken:
    """One token for the life of the process (``EMS_API_TOKEN``); None: no auth."""

    token: str | None

    @property
    def enabled(self) -> bool:
        return bool(self.token)

    def current(self) -> str | None:
        return self.token or None

    def accepted(self) -> list[str]:
        return [self.token] if self.token else []

    def accepts(self, token: str) -> bool:
        return _matches(token, self.accepted())


T = TypeVar("T")


class ReloadingFile(Generic[T]):
    """A file's parsed content, read again whenever its stat (inode, size, mtime) changed.

    ``load`` parses the file and raises :class:`InvalidInput` when it cannot; the first read
    happens here (no file, no start), a later failure keeps the last good content and logs
    ``what`` — a token file or the token store replaced atomically may be missing for a
    moment. One stat per call: cheap enough to do before every request.
    """

    def __init__(self, path: Path, load: Callable[[Path], T], what: str) -> None:
        self.path = Path(path)
        self._load = load
        self._what = what
        self._lock = threading.Lock()
        self._body = load(self.path)
        self._signature = self._stat()

    def _stat(self) -> tuple[int, int, int] | None:
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    def get(self) -> T:
        """The file's content now (the last good one if it cannot be read)."""
        sig = self._stat()
        if sig is None or sig == self._signature:
            return self._body
        with self._lock:
            if sig != self._signature:
                try:
                    self._body = self._load(self.path)
                except InvalidInput as exc:
                    log.warning("keeping the %s read before: %s", self._what, exc.detail)
                self._signature = sig
            return self._body


class TokenFile:
    """A token file, JSON or plain text, read again whenever it changed (see the module
    doc)."""

    enabled = True

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file = ReloadingFile(self.path, read_tokens, "tokens")

    def body(self) -> TokenFileBody:
        """The file's content now (the last good one if it cannot be read)."""
        return self._file.get()

    def current(self) -> str:
        return self.body().current

    def accepted(self, now: datetime | None = None) -> list[str]:
        return self.body().accepted(now or datetime.now(UTC))

    def accepts(self, token: str, now: datetime | None = None) -> bool:
        return _matches(token, self.accepted(now))


def token_source(*, api_token: str | None, api_token_file: Path | None) -> TokenSource:
    """A token file when one is named (it wins over a fixed token), else the fixed token."""
    if api_token_file is not None:
        return TokenFile(api_token_file)
    return StaticToken(api_token)
