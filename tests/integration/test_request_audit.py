"""The request audit trail (issue 28 item 6), against the real service apps.

* every write operation of every service's OpenAPI document leaves exactly one record
  (principal, declared scope, route template, path ids, the status answered); every read
  none; a refused write is recorded as ``anonymous``, ``unknown`` or the under-scoped name;
* no token, body or query string in any record or log line;
* a service delivers its trail over HTTP to a datastore process on a real port with its own
  ``audit``-scoped token; while the datastore is down the records wait and go out when it is
  back; an overflowing queue drops the oldest and counts them.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from served_app import ServedApp, free_port  # type: ignore[import-not-found]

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
from services.orchestrator.stack.principals import issue_service_tokens
from services.twin.app import create_app as twin_app
from services.twin.settings import TwinSettings
from services.ui.app import create_app as ui_app
from services.ui.settings import UiSettings
from shared.audit_trail import AuditTrail
from shared.auth import TOKEN_STORE_NAME, Scope, create_token, declared_scope
from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError, ErrorCode
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import Protocol
from shared.schemas.request_audit import RequestAuditRecord
from shared.service import OPEN_PATHS
from shared.tokens import read_token_file

SERVICES = ("datastore", "estimator", "twin", "controller", "gateway", "ui")
BODY_MARKER = "body-marker-7f3a"
QUERY_MARKER = "query-marker-91c2"
LEGACY = "legacy-admin-token-0123456789"
SIM = {"dataset": "synthetic-seed42", "year": 2023, "start_utc": "2023-01-01T00:00:00Z"}


@pytest.fixture(scope="module")
def tokens(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("audit")
    store = root / TOKEN_STORE_NAME
    out: dict[str, Any] = {"store": store, "root": root}
    for scope in Scope:
        out[scope.value], _ = create_token(store, f"t-{scope.value}", [scope])
    return out


def _apps(tokens: dict[str, Any]) -> dict[str, FastAPI]:
    """The six apps with the token store and no datastore URL: trails in memory only."""
    def common(name: str) -> dict[str, Any]:
        (tokens["root"] / name).mkdir(exist_ok=True)
        return dict(data_dir=tokens["root"] / name, token_store_file=tokens["store"],
                    api_token=LEGACY)

    mapping = load_example(Protocol.modbus_tcp)
    gw = GatewaySettings(**common("gateway"), gateway_audit_to_datastore=False,
                         gateway_tick_s=0.05)
    device = mapping.devices[0]
    return {
        "datastore": datastore_app(DatastoreSettings(**common("datastore"))),
        "estimator": estimator_app(EstimatorSettings(**common("estimator"))),
        "twin": twin_app(TwinSettings(**common("twin"), twin_engine="fake")),
        "controller": controller_app(ControllerSettings(**common("controller"))),
        "gateway": gateway_app(gw, ports=GatewayPorts.from_settings(
            gw, mapping=mapping, drivers={device.id: FakeDriver(device, FakeField())})),
        "ui": ui_app(UiSettings(**common("ui"))),
    }


@pytest.fixture(scope="module")
def clients(tokens: dict[str, Any]) -> Iterator[dict[str, TestClient]]:
    opened = {name: TestClient(app) for name, app in _apps(tokens).items()}
    for c in opened.values():
        c.__enter__()
    yield opened
    for c in opened.values():
        c.__exit__(None, None, None)


def _records(client: TestClient) -> list[RequestAuditRecord]:
    trail: AuditTrail = client.app.state.audit_trail
    trail.flush(10.0)
    if trail.delivers:      # the datastore: its own records are in its database
        page = client.get("/audit/requests", params={"limit": 10_000},
                          headers={"Authorization": f"Bearer {client.admin_token}"})
        assert page.status_code == 200, page.text
        return [RequestAuditRecord.model_validate(r) for r in page.json()["records"]]
    return trail.recent()


def _operations(client: TestClient) -> list[tuple[str, str, str | None, bool]]:
    doc = client.get("/openapi.json").json()
    return [(m.upper(), path, declared_scope(op), bool(op.get("x-ems-computes")))
            for path, item in doc["paths"].items()
            for m, op in item.items() if path not in OPEN_PATHS]


def _call(client: TestClient, method: str, path: str, token: str | None) -> tuple[int, str]:
    url = re.sub(r"\{[^}]+\}", "zz-id", path)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    body = {"json": {"x": BODY_MARKER}} if method in ("POST", "PUT", "PATCH") else {}
    params = {"limit": 1} if path.endswith("/events") else {"q": QUERY_MARKER}
    client.cookies.clear()
    r = client.request(method, url, headers=headers, params=params, **body)
    return r.status_code, r.headers.get("x-request-id", "")


def test_every_write_leaves_one_record_and_no_read_does(
        clients: dict[str, TestClient], tokens: dict[str, Any],
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    admin = tokens["admin"]
    writes = 0
    for service in SERVICES:
        client = clients[service]
        client.admin_token = admin          # type: ignore[attr-defined]
        for method, path, needed, computes in _operations(client):
            before = _records(client)
            status, request_id = _call(client, method, path, admin)
            new = _records(client)[len(before):]
            # the computing POSTs change nothing; a successful append of the trail itself
            # is not recorded (it would record its own delivery), a refused one is
            is_write = method in ("POST", "PUT", "PATCH", "DELETE") and not computes \
                and not (path == "/audit/requests" and status < 400)
            if not is_write:
                assert new == [], (service, method, path, new)
                continue
            writes += 1
            assert len(new) == 1, (service, method, path, new)
            rec = new[0]
            params = re.findall(r"\{([^}:]+)", path)
            assert (rec.service, rec.method, rec.route, rec.status, rec.scope) == \
                (service, method, path, status, needed), (service, method, path, rec)
            assert rec.resource_ids == dict.fromkeys(params, "zz-id"), rec
            assert rec.principal == "t-admin", rec
            assert rec.request_id == request_id
    assert writes >= 15      # the documents have that many writes: none escaped the walk
    everything = "".join(r.model_dump_json() for c in clients.values() for r in _records(c))
    # what the services log (the test's own HTTP client logs its URLs)
    logs = "\n".join(r.getMessage() for r in caplog.records if r.name.startswith("resems"))
    for secret in [*(tokens[s.value] for s in Scope), LEGACY, BODY_MARKER, QUERY_MARKER]:
        assert secret not in everything and secret not in logs


def test_refused_writes_are_recorded(clients: dict[str, TestClient],
                                     tokens: dict[str, Any]) -> None:
    twin = clients["twin"]
    cases = [(None, "anonymous", 401), ("ems_" + "x" * 43, "unknown", 401),
             (tokens["read"], "t-read", 403), (tokens["audit"], "t-audit", 403)]
    for token, principal, status in cases:
        before = len(_records(twin))
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        r = twin.post("/simulations", json=SIM, headers=headers)
        assert r.status_code == status
        new = _records(twin)[before:]
        assert [(x.principal, x.status, x.route, x.scope) for x in new] == \
            [(principal, status, "/simulations", "control")]
    # a read refused is no write: nothing
    before = len(_records(twin))
    assert twin.get("/simulations").status_code == 401
    assert len(_records(twin)) == before


# --- delivery over HTTP to a datastore process ------------------------------------------


def test_a_service_delivers_its_trail_with_its_own_token_and_waits_out_an_outage(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    store = tmp_path / TOKEN_STORE_NAME
    admin, _ = create_token(store, "t-admin", [Scope.ADMIN])
    env = issue_service_tokens(tmp_path, ["twin"])["twin"]
    port = free_port()
    monkeypatch.setenv("EMS_DATASTORE_URL", f"http://127.0.0.1:{port}")
    twin = twin_app(TwinSettings(data_dir=tmp_path, twin_engine="fake",
                                 token_store_file=store,
                                 client_token_file=Path(env["EMS_CLIENT_TOKEN_FILE"])))
    trail: AuditTrail = twin.state.audit_trail
    trail.flush_s = trail.max_backoff_s = 0.2
    h = {"Authorization": f"Bearer {admin}"}
    ds_settings = DatastoreSettings(data_dir=tmp_path, database_url=None, db_schema=None,
                                    token_store_file=store)
    with TestClient(twin) as tc:
        # the datastore is down: the records wait, the failures are counted
        sims = [tc.post("/simulations", json=SIM, headers=h) for _ in range(3)]
        assert all(r.status_code == 201 for r in sims)
        deadline = time.monotonic() + 30
        while trail.failures < 2:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert trail.pending() == 3 and trail.sent == 0
        ready = tc.get("/ready", headers=h).json()
        assert "3 queued" in ready["detail"]["audit"] and "failed" in ready["detail"]["audit"]
        with ServedApp(datastore_app(ds_settings), port):
            assert trail.flush(30.0)
            sim_ids = [r.json()["id"] for r in sims]
            reader = DatastoreClient(f"http://127.0.0.1:{port}", token=admin)
            try:
                page = reader.read_request_audit(service="twin")
                # the creation names the simulation it made (from the answer, not the body)
                assert [(r.principal, r.route, r.resource_ids, r.status)
                        for r in page.records] == [("t-admin", "/simulations", {"sim_id": i}, 201)
                                                   for i in sim_ids]
                sid = sim_ids[0]
                assert tc.delete(f"/simulations/{sid}", headers=h).status_code in (200, 204)
                assert trail.flush(30.0)
                mine = reader.read_request_audit(service="twin", resource=sid).records
                assert [(r.method, r.route) for r in mine] == \
                    [("POST", "/simulations"), ("DELETE", "/simulations/{sim_id}")]
                # the trail's deliveries are not recorded; a token holding only audit reads
                # nothing, read does not read the trail
                assert reader.read_request_audit(service="datastore").records == []
                only_audit, _ = create_token(store, "t-audit-only", [Scope.AUDIT])
                reading, _ = create_token(store, "t-read", [Scope.READ])
                for token, call in ((only_audit, "list_runs"), (only_audit, "read_request_audit"),
                                    (reading, "read_request_audit")):
                    other = DatastoreClient(f"http://127.0.0.1:{port}", token=token)
                    with pytest.raises(EmsError) as err:
                        getattr(other, call)()
                    assert err.value.code is ErrorCode.FORBIDDEN
                    other.close()
            finally:
                reader.close()
    assert admin not in caplog.text
    assert read_token_file(Path(env["EMS_CLIENT_TOKEN_FILE"])).current not in caplog.text


def test_a_full_queue_drops_the_oldest_and_counts_them(caplog: pytest.LogCaptureFixture
                                                       ) -> None:
    calls: list[int] = []

    def down(batch: list[RequestAuditRecord]) -> None:
        calls.append(len(batch))
        raise OSError("connection refused")

    trail = AuditTrail("twin", down, target="http://127.0.0.1:9", max_queue=3, flush_s=0.05,
                       max_backoff_s=0.05)
    recs = [_record(i) for i in range(5)]
    with caplog.at_level(logging.ERROR):
        for r in recs:
            trail.record(r)
    assert trail.dropped == 2 and [r.record_id for r in trail.recent()] == \
        [r.record_id for r in recs[2:]]
    assert "2 dropped" in trail.status()
    drops = [m for m in caplog.messages if "queue full" in m]
    assert len(drops) == 1          # rate-limited: one line for both
    trail.close(1.0)


def _record(i: int) -> RequestAuditRecord:
    return RequestAuditRecord(record_id=f"{i:032x}", request_id=f"{i:032x}",
                              time_utc=datetime(2026, 1, 1, tzinfo=UTC), service="twin",
                              principal="p", scope="control", method="POST",
                              route="/simulations", status=201)


def test_a_retried_batch_is_stored_once() -> None:
    """The delivery failed after the datastore stored it (the answer was lost): the retry
    sends the same records, which are skipped."""
    stored: dict[str, RequestAuditRecord] = {}
    attempts = 0

    def lossy(batch: list[RequestAuditRecord]) -> None:
        nonlocal attempts
        attempts += 1
        for r in batch:
            stored.setdefault(r.record_id, r)
        if attempts == 1:
            raise OSError("answer lost")

    trail = AuditTrail("twin", lossy, target="x", flush_s=0.05, max_backoff_s=0.05)
    for i in range(4):
        trail.record(_record(i))
    assert trail.flush(10.0)
    trail.close(1.0)
    assert attempts >= 2 and len(stored) == 4 and trail.sent == 4


def test_without_a_datastore_url_the_trail_says_once_it_stays_in_memory(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.delenv("EMS_DATASTORE_URL", raising=False)
    with caplog.at_level(logging.INFO, logger="resems.batch_queue"):
        app = twin_app(TwinSettings(data_dir=tmp_path, twin_engine="fake"))
        with TestClient(app) as tc:
            for _ in range(3):
                assert tc.post("/simulations", json=SIM).status_code == 201
            ready = tc.get("/ready").json()
    said = [m for m in caplog.messages if "memory only" in m]
    assert len(said) == 1 and "twin" in said[0]
    assert len(app.state.audit_trail.recent()) == 3
    assert ready["detail"]["audit"].startswith("to memory only")
