"""Principals and scopes (issue 28): the token store, the guard's answers, anonymous reads,
the failed-authentication log, ``ems token create/list/revoke``, the services' own tokens."""

from __future__ import annotations

import logging
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from services.orchestrator.stack.principals import SERVICE_SCOPES, issue_service_tokens
from shared.auth import (
    TOKEN_STORE_NAME,
    Authenticator,
    Requires,
    Scope,
    TokenStore,
    check_anonymous_reads,
    create_token,
    effective_scopes,
    key_path,
    parse_duration,
    parse_scopes,
    read_store,
    revoke_token,
)
from shared.errors import Conflict, InvalidInput, NotFound
from shared.service import create_service_app
from shared.settings import ServiceSettings
from shared.tokens import StaticToken, read_token_file

NOW = datetime(2026, 12, 18, 12, 0, tzinfo=UTC)


def test_scopes_imply_read_and_admin_implies_all() -> None:
    assert effective_scopes([Scope.TRAIN]) == {Scope.TRAIN, Scope.READ}
    assert effective_scopes([Scope.ADMIN]) == set(Scope)
    assert effective_scopes([]) == set()
    assert parse_scopes("operate, read") == [Scope.READ, Scope.OPERATE]
    with pytest.raises(InvalidInput, match="unknown scope 'root'"):
        parse_scopes("read,root")
    assert parse_duration("30d") == timedelta(days=30)
    with pytest.raises(InvalidInput):
        parse_duration("0d")


def test_the_store_holds_hmacs_and_knows_expiry_and_revocation(tmp_path: Path) -> None:
    store = tmp_path / TOKEN_STORE_NAME
    token, _ = create_token(store, "dash", [Scope.READ], now=NOW,
                                expires_in=timedelta(hours=1))
    assert token.startswith("ems_") and token not in store.read_text()
    assert store.stat().st_mode & 0o777 == 0o600 and key_path(store).stat().st_mode & 0o777 == 0o600
    ts = TokenStore(store)
    principal, why = ts.lookup(token, NOW)
    assert why == "ok" and principal is not None and principal.name == "dash"
    assert ts.lookup(token, NOW + timedelta(hours=2)) == (None, "expired")
    assert ts.lookup("ems_" + "y" * 43, NOW) == (None, "unknown")
    with pytest.raises(Conflict, match="exists"):
        create_token(store, "dash", [Scope.ADMIN], now=NOW)
    revoke_token(store, "dash", now=NOW)
    assert ts.lookup(token, NOW) == (None, "revoked")     # read again: its stat changed
    with pytest.raises(NotFound):
        revoke_token(store, "nobody")
    # a revoked name may be issued again; the old token stays refused
    fresh, _ = create_token(store, "dash", [Scope.READ], now=NOW)
    assert ts.lookup(fresh, NOW)[1] == "ok" and ts.lookup(token, NOW)[1] == "unknown"
    # the same token hashed under another key does not match: the store alone is not enough
    key_path(store).write_text("00" * 32)
    assert TokenStore(store).lookup(fresh, NOW)[0] is None


def test_the_legacy_token_is_admin(tmp_path: Path) -> None:
    auth = Authenticator(StaticToken("legacy-token-0123456789"))
    principal, why = auth.authenticate("Bearer legacy-token-0123456789")
    assert why == "ok" and principal is not None and principal.grants(Scope.ADMIN)
    assert auth.authenticate("") == (None, "missing")
    assert auth.authenticate("Basic abc") == (None, "unknown")


def _app(tmp_path: Path, **kw: object) -> TestClient:
    store = tmp_path / TOKEN_STORE_NAME
    create_token(store, "reader", [Scope.READ])
    app = create_service_app(service="demo", description="test app",
                             settings=ServiceSettings(token_store_file=store, **kw))

    @app.get("/things", dependencies=[Requires(Scope.READ)])
    def things() -> list[int]:
        return [1]

    @app.post("/things", status_code=201, dependencies=[Requires(Scope.TRAIN)])
    def add() -> None:
        return None

    return TestClient(app)


def test_reads_need_a_token_and_writes_their_scope(tmp_path: Path) -> None:
    c = _app(tmp_path)
    token, _ = create_token(tmp_path / TOKEN_STORE_NAME, "trainer", [Scope.TRAIN])
    r = c.get("/things")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert c.get("/health").status_code == 200
    assert c.get("/ready").status_code == 401
    reader = read_store(tmp_path / TOKEN_STORE_NAME)  # nothing in it gives the reader's token
    assert [t.name for t in reader.tokens] == ["reader", "trainer"]
    h = {"Authorization": f"Bearer {token}"}
    assert c.get("/things", headers=h).json() == [1]
    assert c.post("/things", headers=h).status_code == 201


def test_an_under_scoped_token_gets_403_naming_the_scope(tmp_path: Path) -> None:
    c = _app(tmp_path)
    token, _ = create_token(tmp_path / TOKEN_STORE_NAME, "viewer", [Scope.READ])
    r = c.post("/things", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 403 and r.json()["code"] == "forbidden"
    assert r.json()["scope"] == "train" and token not in r.text


def test_anonymous_reads_only_when_allowed_and_only_on_loopback(tmp_path: Path) -> None:
    c = _app(tmp_path, allow_anonymous_reads=True)
    assert c.get("/things").status_code == 200
    assert c.post("/things").status_code == 401
    check_anonymous_reads(True, "127.0.0.1")
    check_anonymous_reads(True, "::1")
    check_anonymous_reads(False, "0.0.0.0")
    with pytest.raises(Conflict, match="loopback"):
        check_anonymous_reads(True, "0.0.0.0")


def test_failed_authentications_are_counted_and_logged_rate_limited(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    c = _app(tmp_path)
    secret = "ems_" + "s" * 43
    with caplog.at_level(logging.WARNING, logger="resems.auth"):
        for _ in range(5):
            assert c.get("/things", headers={"Authorization": f"Bearer {secret}"}
                         ).status_code == 401
    lines = [r.getMessage() for r in caplog.records if r.name == "resems.auth"]
    assert len(lines) == 1 and "1 failed authentication" in lines[0]
    assert c.app.state.auth.failures == 5     # type: ignore[attr-defined]
    assert all(secret not in line for line in lines)


def test_ems_up_gives_each_service_its_own_token(tmp_path: Path) -> None:
    env = issue_service_tokens(tmp_path, ["datastore", "controller", "ui"])
    store = TokenStore(tmp_path / TOKEN_STORE_NAME)
    seen = set()
    for service, e in env.items():
        path = Path(e["EMS_CLIENT_TOKEN_FILE"])
        assert path.stat().st_mode & 0o777 == 0o600
        token = read_token_file(path).current
        principal, _ = store.lookup(token, datetime.now(UTC))
        assert principal is not None and principal.name == f"svc-{service}"
        assert principal.scopes == frozenset(SERVICE_SCOPES[service])
        seen.add(token)
    assert len(seen) == 3
    # a second start keeps them (a stack taken over keeps talking)
    again = issue_service_tokens(tmp_path, ["controller"])
    assert read_token_file(Path(again["controller"]["EMS_CLIENT_TOKEN_FILE"])).current in seen


def test_the_runner_gets_a_token_of_its_own_and_an_audit_token_reads_nothing(
        tmp_path: Path) -> None:
    from services.orchestrator.stack.principals import RUNNER, runner_token_file
    from services.orchestrator.stack.processes import Stack
    from shared.settings import ClientUrls

    assert runner_token_file(tmp_path) is None
    env = issue_service_tokens(tmp_path, ["controller", RUNNER])
    path = runner_token_file(tmp_path)
    assert path is not None and str(path) == env[RUNNER]["EMS_CLIENT_TOKEN_FILE"]
    principal, _ = TokenStore(tmp_path / TOKEN_STORE_NAME).lookup(
        read_token_file(path).current, datetime.now(UTC))
    assert principal is not None and principal.name == "svc-runner"
    assert principal.scopes == {Scope.CONTROL, Scope.TRAIN}
    assert not principal.grants(Scope.ADMIN) and not principal.grants(Scope.AUDIT)
    # `ems run` / `ems study` against the stack send it (the admin token stays the stack's)
    handles = type("Handles", (), {"data_dir": tmp_path, "client_tls": None})()
    update = Stack(ClientUrls(), "admin-token", handles, started=False).settings_update()
    assert update["client_token_file"] == path and update["api_token"] == "admin-token"
    # audit grants itself only; every other scope implies read
    assert effective_scopes([Scope.AUDIT]) == {Scope.AUDIT}
    assert effective_scopes([Scope.AUDIT, Scope.CONTROL]) == {Scope.AUDIT, Scope.CONTROL,
                                                               Scope.READ}
    assert Scope.AUDIT in effective_scopes([Scope.ADMIN])


def test_token_commands(tmp_path: Path) -> None:
    from services.cli import make_app

    app = make_app()

    runner = CliRunner()
    made = runner.invoke(app, ["token", "create", "dash", "--scope", "read,operate",
                               "--expires", "30d", "--data-dir", str(tmp_path)])
    assert made.exit_code == 0, made.output
    token = made.stdout.strip().splitlines()[-1]
    assert token.startswith("ems_")
    listed = runner.invoke(app, ["token", "list", "--data-dir", str(tmp_path)])
    assert listed.exit_code == 0 and "dash\tread,operate" in listed.stdout
    assert token not in listed.stdout and "\tok" in listed.stdout
    bad = runner.invoke(app, ["token", "create", "x", "--scope", "root",
                              "--data-dir", str(tmp_path)])
    assert bad.exit_code != 0 and "unknown scope" in bad.output
    gone = runner.invoke(app, ["token", "revoke", "dash", "--data-dir", str(tmp_path)])
    assert gone.exit_code == 0
    assert "revoked" in runner.invoke(app, ["token", "list", "--data-dir", str(tmp_path)]).stdout
