"""The token file (issue 26): creation, reuse, rotation with grace, and its readers."""

from __future__ import annotations

import json
import os
import stat
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from shared.clients.base import ServiceClient
from shared.errors import Conflict, InvalidInput
from shared.service import create_service_app
from shared.settings import ServiceSettings
from shared.tokens import (
    MIN_TOKEN_CHARS,
    StaticToken,
    TokenFile,
    TokenFileBody,
    accepts_bearer,
    ensure_token_file,
    plain_token,
    read_token_file,
    read_tokens,
    rotate_token_file,
    write_token_file,
)

T0 = datetime(2025, 3, 1, 12, 0, tzinfo=UTC)
OLD = "o" * 43
NEW = "n" * 43


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_a_new_file_is_private_and_reused(tmp_path: Path) -> None:
    path = tmp_path / "ems-token.json"
    first = ensure_token_file(path, None, grace_s=600, now=T0)
    assert _mode(path) == 0o600
    assert len(first.current) >= 43 and first.previous == []
    again = ensure_token_file(path, None, grace_s=600, now=T0 + timedelta(days=3))
    assert again == first            # every later start: the same token
    assert read_token_file(path) == first
    assert not list(tmp_path.glob(".*.tmp"))   # the atomic write left nothing behind


def test_rotation_keeps_the_old_token_for_the_grace_period(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    write_token_file(path, TokenFileBody(current=OLD, issued_utc=T0))
    body = rotate_token_file(path, grace_s=600, now=T0, new=NEW)
    assert body.current == NEW and read_token_file(path) == body and _mode(path) == 0o600
    assert body.accepted(T0 + timedelta(seconds=599)) == [NEW, OLD]
    assert body.accepted(T0 + timedelta(seconds=600)) == [NEW]   # valid *until*, exclusive
    # a second rotation: the first's old token still has its own grace, the expired go
    later = rotate_token_file(path, grace_s=60, now=T0 + timedelta(seconds=30), new="x" * 43)
    assert later.accepted(T0 + timedelta(seconds=31)) == ["x" * 43, OLD, NEW]
    assert later.accepted(T0 + timedelta(seconds=91)) == ["x" * 43, OLD]
    assert later.accepted(T0 + timedelta(seconds=601)) == ["x" * 43]
    gone = rotate_token_file(path, grace_s=0, now=T0 + timedelta(seconds=700), new="y" * 43)
    assert gone.accepted(T0 + timedelta(seconds=700)) == ["y" * 43]
    assert gone.retired(OLD) and gone.retired(NEW) and not gone.retired("y" * 43)


def test_an_explicit_token_becomes_current_but_a_retired_one_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    ensure_token_file(path, OLD, grace_s=600, now=T0)
    assert read_token_file(path).current == OLD
    body = ensure_token_file(path, NEW, grace_s=600, now=T0)   # the user's new EMS_API_TOKEN
    assert body.current == NEW and body.accepted(T0) == [NEW, OLD]
    # giving the old one again would silently undo the change: refused, nothing written
    with pytest.raises(Conflict, match="retired"):
        ensure_token_file(path, OLD, grace_s=600, now=T0 + timedelta(days=30))
    assert read_token_file(path).current == NEW
    with pytest.raises(InvalidInput, match="at least"):
        ensure_token_file(path, "short", grace_s=600)
    assert len("short") < MIN_TOKEN_CHARS


def test_a_file_others_can_read_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    ensure_token_file(path, None, grace_s=600)
    os.chmod(path, 0o644)
    with pytest.raises(Conflict, match="chmod 600"):
        ensure_token_file(path, None, grace_s=600)
    with pytest.raises(Conflict, match="ems token rotate"):
        rotate_token_file(path, grace_s=600)


def test_malformed_or_missing_files_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(InvalidInput, match="no token file"):
        read_token_file(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"version": 1, "current": "short", "issued_utc": T0.isoformat()}))
    with pytest.raises(InvalidInput, match="malformed"):
        read_token_file(bad)
    with pytest.raises(InvalidInput, match="no token file"):
        TokenFile(tmp_path / "none.json")   # a service does not start without one


def test_a_reader_follows_the_file_and_keeps_the_last_good_one(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    write_token_file(path, TokenFileBody(current=OLD, issued_utc=T0))
    reader = TokenFile(path)
    assert reader.current() == OLD and reader.accepts(OLD) and not reader.accepts(NEW)
    rotate_token_file(path, grace_s=3600, new=NEW)
    assert reader.current() == NEW and reader.accepts(NEW) and reader.accepts(OLD)
    assert not reader.accepts(OLD, now=datetime.now(UTC) + timedelta(hours=2))
    path.unlink()                                   # gone for a moment: the last good one
    assert reader.current() == NEW and reader.accepts(NEW)
    path.write_text("{not json")                    # unreadable: the last good one too
    assert reader.current() == NEW
    assert not reader.accepts("") and not reader.accepts("n" * 42)


def test_static_tokens() -> None:
    assert not StaticToken(None).enabled and StaticToken(None).accepted() == []
    assert not StaticToken(None).accepts("")
    s = StaticToken(OLD)
    assert s.enabled and s.current() == OLD and s.accepts(OLD) and not s.accepts(NEW)
    assert accepts_bearer(s, f"Bearer {OLD}") and not accepts_bearer(s, OLD)
    assert not accepts_bearer(s, f"Basic {OLD}")


def _app(settings: ServiceSettings) -> TestClient:
    app = create_service_app(service="t", settings=settings, description="t")

    @app.post("/write")
    def write() -> dict[str, bool]:
        return {"ok": True}

    return TestClient(app)


def test_a_service_with_a_token_file_accepts_old_and_new_during_grace(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    write_token_file(path, TokenFileBody(current=OLD, issued_utc=T0))
    client = _app(ServiceSettings(api_token_file=path, data_dir=tmp_path))

    def status(token: str | None) -> int:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return client.post("/write", headers=headers).status_code

    assert (status(OLD), status(NEW), status(None)) == (200, 401, 401)
    # the running app sees the rotation at its next request: no restart
    rotate_token_file(path, grace_s=3600, new=NEW)
    assert (status(OLD), status(NEW)) == (200, 200)
    # the grace period over (written so by a later rotation's record): old refused
    body = read_token_file(path)
    expired = body.model_copy(update={"previous": [p.model_copy(update={
        "valid_until_utc": datetime.now(UTC) - timedelta(seconds=1)}) for p in body.previous]})
    write_token_file(path, expired)
    assert (status(OLD), status(NEW)) == (401, 200)
    problem = client.post("/write", headers={"Authorization": f"Bearer {OLD}"})
    assert problem.headers["content-type"].startswith("application/problem+json")
    assert problem.json()["code"] == "unauthorized"
    # the OpenAPI document declares the token (a token file is auth too)
    assert "bearerAuth" in client.get("/openapi.json").json()["components"]["securitySchemes"]


def test_a_token_file_wins_over_a_fixed_token(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    write_token_file(path, TokenFileBody(current=NEW, issued_utc=T0))
    settings = ServiceSettings(api_token=OLD, api_token_file=path, data_dir=tmp_path)
    assert isinstance(settings.api_tokens(), TokenFile)
    assert settings.api_tokens().accepted() == [NEW]


def test_a_client_sends_the_current_token_of_the_file(tmp_path: Path) -> None:
    path = tmp_path / "t.json"
    write_token_file(path, TokenFileBody(current=OLD, issued_utc=T0))
    seen: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request.headers.get("authorization", ""))
        return httpx.Response(200, json={})

    http = httpx.Client(transport=httpx.MockTransport(handler), base_url="http://t")
    client = ServiceClient(token=TokenFile(path), http=http)
    client.request("GET", "/a")
    rotate_token_file(path, grace_s=60, new=NEW)
    client.request("GET", "/b")
    assert seen == [f"Bearer {OLD}", f"Bearer {NEW}"]
    ServiceClient(token="fixed", http=http).request("GET", "/c")
    ServiceClient(token=None, http=http).request("GET", "/d")
    assert seen[2:] == ["Bearer fixed", ""]


def test_back_to_back_rotations_are_each_seen(tmp_path: Path) -> None:
    """Same size, maybe the same (freed) inode, within one tick of the file clock: the writer
    moves the mtime, so a reader's change check never misses one."""
    path = tmp_path / "t.json"
    write_token_file(path, TokenFileBody(current=OLD, issued_utc=T0))
    reader = TokenFile(path)
    for i in range(20):
        token = f"{i:02d}" + "k" * 41
        write_token_file(path, TokenFileBody(current=token, issued_utc=T0))
        assert reader.current() == token


# --- a plain-text token file (the Docker and Kubernetes secrets convention) ---------------


def test_a_plain_text_file_is_the_one_current_token(tmp_path: Path) -> None:
    path = tmp_path / "ems_api_token"
    path.write_text(OLD + "\n")        # as `echo … > secret` writes it
    body = read_tokens(path)
    assert body.current == OLD and body.previous == [] and body.accepted(T0) == [OLD]
    reader = TokenFile(path)
    assert reader.current() == OLD and reader.accepts(OLD) and not reader.accepts(OLD + "\n")
    path.write_text(NEW + "\r\n")      # replaced in place: read again, no grace for the old
    assert reader.current() == NEW and reader.accepted() == [NEW] and not reader.accepts(OLD)
    path.write_text("  \n" + json.dumps(TokenFileBody(current=OLD, issued_utc=T0)
                                        .model_dump(mode="json")))
    assert reader.current() == OLD     # a first non-blank "{": the JSON token file


@pytest.mark.parametrize(("content", "why"), [
    ("", "is empty"), ("\n", "is empty"),
    ("s" * (MIN_TOKEN_CHARS - 1) + "\n", f"has {MIN_TOKEN_CHARS - 1} characters"),
    (OLD + "\n" + NEW + "\n", "not one token"), (OLD + "\n\n", "not one token"),
    (f"{OLD} {NEW}", "not one token"), ("\t" + OLD, "not one token"),
])
def test_a_plain_text_file_that_is_not_one_token_is_refused(tmp_path: Path, content: str,
                                                            why: str) -> None:
    path = tmp_path / "token"
    path.write_text(content, newline="")
    with pytest.raises(InvalidInput, match=why):
        read_tokens(path)
    with pytest.raises(InvalidInput, match=why):
        TokenFile(path)                # a service does not start with it
    (tmp_path / "bin").write_bytes(b"\xff\xfe" + b"x" * 20)
    with pytest.raises(InvalidInput, match="neither JSON nor UTF-8"):
        read_tokens(tmp_path / "bin")


def test_rotation_and_the_writers_leave_a_plain_text_file_alone(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text(OLD + "\n")
    path.chmod(0o600)
    for call in (lambda: read_token_file(path), lambda: rotate_token_file(path, grace_s=60),
                 lambda: ensure_token_file(path, None, grace_s=60)):
        with pytest.raises(InvalidInput, match=r"plain text .*replacing its content"):
            call()
    assert path.read_text() == OLD + "\n"
    assert plain_token(path) == OLD
    assert plain_token(tmp_path / "none") is None
    write_token_file(tmp_path / "t.json", TokenFileBody(current=NEW, issued_utc=T0))
    assert plain_token(tmp_path / "t.json") is None


def test_a_service_with_a_plain_text_token_file(tmp_path: Path) -> None:
    path = tmp_path / "token"
    path.write_text(OLD + "\n")
    client = _app(ServiceSettings(api_token_file=path, data_dir=tmp_path))

    def status(token: str) -> int:
        return client.post("/write", headers={"Authorization": f"Bearer {token}"}).status_code

    assert (status(OLD), status(NEW)) == (200, 401)
    # replaced as Kubernetes updates a mounted secret: a new file moved into place (a reader
    # notices by inode, size or mtime; an in-place rewrite of the same size within one tick
    # of the file clock would go unseen until the next change)
    fresh = tmp_path / "token.new"
    fresh.write_text(NEW + "\n")
    os.replace(fresh, path)
    assert (status(OLD), status(NEW)) == (401, 200)


def test_ems_up_takes_a_plain_text_file_as_the_token_and_a_json_one_as_the_file(
        tmp_path: Path) -> None:
    from services.orchestrator.settings import OrchestratorSettings
    from services.orchestrator.stack.processes import TOKEN_FILE_NAME, stack_token_file

    data = tmp_path / "var"
    plain = tmp_path / "secret"
    plain.write_text(OLD + "\n")
    # a plain-text secret sets the data directory's token file, winning over EMS_API_TOKEN
    settings = OrchestratorSettings(data_dir=data, api_token=NEW, api_token_file=plain)
    token = stack_token_file(settings, data)
    assert (token.path, token.explicit) == (data / TOKEN_FILE_NAME, OLD)
    token.ensure(grace_s=600)
    assert read_token_file(data / TOKEN_FILE_NAME).current == OLD
    assert read_tokens(plain).current == OLD      # the secret itself is left as it was
    rotate_token_file(data / TOKEN_FILE_NAME, grace_s=0)
    # the secret still holds the retired token: a start refuses it, naming the file
    with pytest.raises(Conflict, match=f"plain-text token file {plain}.*retired"):
        stack_token_file(settings, data).ensure(grace_s=600)
    own = tmp_path / "own.json"
    write_token_file(own, TokenFileBody(current=NEW, issued_utc=T0))
    token = stack_token_file(OrchestratorSettings(data_dir=data, api_token_file=own), data)
    assert (token.path, token.explicit) == (own, None)
    token = stack_token_file(OrchestratorSettings(data_dir=data, api_token=NEW), data)
    assert (token.path, token.explicit, token.given_as) == (data / TOKEN_FILE_NAME, NEW,
                                                            "EMS_API_TOKEN")
    # a named file that is not there yet: the stack's JSON file is created there
    token = stack_token_file(OrchestratorSettings(data_dir=data,
                                                  api_token_file=tmp_path / "new.json"), data)
    assert (token.path, token.explicit) == (tmp_path / "new.json", None)
