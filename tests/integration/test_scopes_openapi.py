"""Principals and scopes, tested from the OpenAPI documents (issue 28).

For every operation of every service app (in-process, with a token store and the legacy API
token): a missing, a wrong, an expired and a revoked token get 401, a token without the
operation's scope 403, and a token with it neither; a refused write changes nothing. An
operation that declares no scope fails the test. The table of operation classes × principals
this test measures is the one in docs/architecture.md (``EMS_PRINT_SCOPE_TABLE=1`` prints it).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from services.controller.app import create_app as controller_app
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as datastore_app
from services.datastore.settings import DatastoreSettings
from services.estimator.app import create_app as estimator_app
from services.estimator.settings import EstimatorSettings
from services.gateway.app import GatewayPorts
from services.gateway.app import create_app as gateway_app
from services.gateway.drivers.fake import FakeDriver, FakeField
from services.gateway.settings import GatewaySettings
from services.twin.app import create_app as twin_app
from services.twin.settings import TwinSettings
from services.ui.app import create_app as ui_app
from services.ui.settings import UiSettings
from shared.auth import TOKEN_STORE_NAME, Scope, create_token, declared_scope, revoke_token
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import Protocol
from shared.service import OPEN_PATHS

REPO = Path(__file__).resolve().parents[2]
ADMIN_TOKEN = "legacy-admin-token-0123456789"
NOWHERE = "http://127.0.0.1:9"        # the discard port: peers are unreachable (503)
PUBLIC_OPERATIONS = {("ui", "GET", "/api/session"), ("ui", "POST", "/api/logout")}
"""Operations that check their own credential (a session cookie) or none; with a reason each:
the login probe says whether a login is needed, the logout's credential is its cookie."""
PRINCIPALS = ("anonymous", "read", "operate", "control", "train", "admin", "audit")
REFUSED = ("missing", "wrong", "expired", "revoked")


@pytest.fixture(scope="module")
def tokens(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A token store with one token per scope, an expired and a revoked one."""
    root = tmp_path_factory.mktemp("scopes")
    store = root / TOKEN_STORE_NAME
    out: dict[str, Any] = {"store": store, "root": root}
    for scope in Scope:
        out[scope.value], _ = create_token(store, f"t-{scope.value}", [scope])
    long_ago = datetime.now(UTC) - timedelta(days=2)
    out["expired"], _ = create_token(store, "t-expired", [Scope.ADMIN], now=long_ago,
                                     expires_in=timedelta(days=1))
    out["revoked"], _ = create_token(store, "t-revoked", [Scope.ADMIN])
    revoke_token(store, "t-revoked")
    out["wrong"] = "ems_" + "x" * 43
    return out


def _common(tokens: dict[str, Any], name: str) -> dict[str, Any]:
    return dict(data_dir=tokens["root"] / name, api_token=ADMIN_TOKEN,
                token_store_file=tokens["store"])


def _apps(tokens: dict[str, Any]) -> dict[str, FastAPI]:
    urls = dict(datastore_url=NOWHERE, estimator_url=NOWHERE, twin_url=NOWHERE,
                controller_url=NOWHERE)
    mapping = load_example(Protocol.modbus_tcp)
    gw_settings = GatewaySettings(**_common(tokens, "gateway"), gateway_audit_to_datastore=False,
                                  gateway_tick_s=0.05)
    device = mapping.devices[0]
    gateway = gateway_app(gw_settings, ports=GatewayPorts.from_settings(
        gw_settings, mapping=mapping, drivers={device.id: FakeDriver(device, FakeField())}))
    return {
        "datastore": datastore_app(DatastoreSettings(**_common(tokens, "datastore"))),
        "estimator": estimator_app(EstimatorSettings(**_common(tokens, "estimator"), **urls)),
        "twin": twin_app(TwinSettings(**_common(tokens, "twin"), twin_engine="fake")),
        "controller": controller_app(ControllerSettings(**_common(tokens, "controller"), **urls)),
        "gateway": gateway,
        "ui": ui_app(UiSettings(**_common(tokens, "ui"), **urls)),
    }


@pytest.fixture(scope="module")
def clients(tokens: dict[str, Any]) -> Iterator[dict[str, TestClient]]:
    for name in ("datastore", "estimator", "twin", "controller", "gateway", "ui"):
        (tokens["root"] / name).mkdir(exist_ok=True)
    opened = {name: TestClient(app) for name, app in _apps(tokens).items()}
    for c in opened.values():
        c.__enter__()
    yield opened
    for c in opened.values():
        c.__exit__(None, None, None)


def _operations(client: TestClient) -> list[tuple[str, str, dict[str, Any]]]:
    doc = client.get("/openapi.json").json()
    return [(method.upper(), path, op) for path, item in doc["paths"].items()
            for method, op in item.items()]


def _call(client: TestClient, method: str, path: str, token: str | None) -> int:
    url = re.sub(r"\{[^}]+\}", "zz-none", path)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    body = {"json": {}} if method in ("POST", "PUT", "PATCH") else {}
    client.cookies.clear()      # a login's session cookie must not carry over to the next call
    # the event stream runs until the client leaves: one event, then it ends
    params = {"limit": 1} if path.endswith("/events") else {}
    return client.request(method, url, headers=headers, params=params, **body).status_code


def _holds(principal: str, needed: str) -> bool:
    # every scope but audit (append audit records, nothing else) implies read
    return principal == needed or principal == "admin" or (
        needed == "read" and principal not in ("anonymous", "audit"))


def _measure(clients: dict[str, TestClient], tokens: dict[str, Any]
             ) -> dict[tuple[str, str], set[str]]:
    """{(operation class, principal): the statuses seen}; asserts each operation's rules."""
    seen: dict[tuple[str, str], set[str]] = {}
    for service, client in clients.items():
        for method, path, op in _operations(client):
            if path in OPEN_PATHS or (service, method, path) in PUBLIC_OPERATIONS:
                assert op["security"] == [], (service, method, path)
                continue
            needed = declared_scope(op)
            assert needed is not None, f"{service} {method} {path} declares no scope"
            for refused in REFUSED:
                status = _call(client, method, path, tokens[refused] if refused != "missing"
                               else None)
                assert status == 401, (service, method, path, refused, status)
            for principal in PRINCIPALS:
                token = tokens[principal] if principal != "anonymous" else None
                status = _call(client, method, path, token)
                if principal == "anonymous":
                    assert status == 401, (service, method, path, status)
                    outcome = "401"
                elif _holds(principal, needed):
                    assert status not in (401, 403) and (status < 500 or status == 503), \
                        (service, method, path, principal, status)
                    outcome = "ok"
                else:
                    assert status == 403, (service, method, path, principal, status)
                    outcome = "403"
                seen.setdefault((needed, principal), set()).add(outcome)
    return seen


def _table(seen: dict[tuple[str, str], set[str]]) -> str:
    classes = [s.value for s in Scope if any(k[0] == s.value for k in seen)]
    lines = ["| operations needing | " + " | ".join(PRINCIPALS) + " |",
             "|---|" + "---|" * len(PRINCIPALS)]
    for needed in classes:
        cells = ["/".join(sorted(seen[(needed, p)])) for p in PRINCIPALS]
        lines.append(f"| `{needed}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def test_every_operation_checks_its_scope(clients: dict[str, TestClient],
                                          tokens: dict[str, Any]) -> None:
    table = _table(_measure(clients, tokens))
    if os.environ.get("EMS_PRINT_SCOPE_TABLE"):
        print("\n" + table)
    assert table in (REPO / "docs" / "architecture.md").read_text(), \
        "docs/architecture.md's scope table is out of date:\n" + table


def test_a_refused_write_changes_nothing(clients: dict[str, TestClient],
                                         tokens: dict[str, Any]) -> None:
    ds, twin = clients["datastore"], clients["twin"]
    admin = {"Authorization": f"Bearer {tokens['admin']}"}
    run = {"run_id": "scopes-1", "scenario": "S0", "year": 2023, "dataset": "d",
           "building_fingerprint": "f", "code_version": "v"}
    sim = {"dataset": "synthetic-seed42", "year": 2023, "start_utc": "2023-01-01T00:00:00Z"}
    before = ds.get("/runs", headers=admin).json(), twin.get("/simulations", headers=admin).json()
    for who in ("read", "train", "wrong", "revoked", "expired"):
        h = {"Authorization": f"Bearer {tokens[who]}"}
        assert ds.post("/runs", json=run, headers=h).status_code in (401, 403)
        assert twin.post("/simulations", json=sim, headers=h).status_code in (401, 403)
    assert ds.get("/runs", headers=admin).json() == before[0]
    assert twin.get("/simulations", headers=admin).json() == before[1]
    # the same write with the scope goes through: the refusal was the token's, not the body's
    assert ds.post("/runs", json=run,
                   headers={"Authorization": f"Bearer {tokens['control']}"}).status_code == 201


def test_a_revoked_token_is_refused_at_the_next_request(clients: dict[str, TestClient],
                                                        tokens: dict[str, Any]) -> None:
    token, _ = create_token(tokens["store"], "t-short-lived", [Scope.READ])
    h = {"Authorization": f"Bearer {token}"}
    assert clients["estimator"].get("/models", headers=h).status_code == 200
    revoke_token(tokens["store"], "t-short-lived")
    r = clients["estimator"].get("/models", headers=h)
    assert r.status_code == 401 and r.json()["detail"] == "the bearer token was revoked"
    assert token not in r.text


def test_the_store_keeps_no_token(tokens: dict[str, Any]) -> None:
    text = tokens["store"].read_text()
    for scope in Scope:
        assert tokens[scope.value] not in text
    assert oct(tokens["store"].stat().st_mode & 0o777) == "0o600"
