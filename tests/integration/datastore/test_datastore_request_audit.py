"""``POST/GET /audit/requests`` on SQLite and PostgreSQL: idempotent appends, every filter,
the half-open time range and the cursor; scopes ``audit`` to write, ``admin`` to read."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime, timedelta

import pytest
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from services.datastore.settings import DatastoreSettings
from shared.auth import TOKEN_STORE_NAME, Scope, create_token
from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError, ErrorCode
from shared.schemas.request_audit import RequestAuditRecord


@pytest.fixture
def t0() -> datetime:
    """A time window of the test's own (PostgreSQL's schema is shared by the session)."""
    return datetime(2026, 3, 1, tzinfo=UTC) + timedelta(hours=uuid.uuid4().int % 500_000)


def _window(t0: datetime) -> dict[str, datetime]:
    return {"start_utc": t0, "end_utc": t0 + timedelta(minutes=1)}


def _rec(t0: datetime, i: int, **kw: object) -> RequestAuditRecord:
    base: dict[str, object] = dict(
        record_id=uuid.uuid4().hex, request_id=uuid.uuid4().hex,
        time_utc=t0 + timedelta(seconds=i), service="twin", principal="svc-runner",
        scope="control", method="POST", route="/simulations", resource_ids={}, status=201)
    return RequestAuditRecord.model_validate(base | kw)


@pytest.fixture
def api(settings: DatastoreSettings, tmp_path):
    store = tmp_path / TOKEN_STORE_NAME
    tokens = {s.value: create_token(store, f"t-{s.value}", [s])[0] for s in Scope}
    secured = settings.model_copy(update={"token_store_file": store})
    with TestClient(create_app(secured)) as tc:
        yield {name: DatastoreClient(http=tc, token=tok) for name, tok in tokens.items()}


def test_appends_are_idempotent_and_need_the_audit_scope(api, t0) -> None:
    batch = [_rec(t0, i) for i in range(5)]
    first = api["audit"].write_request_audit(batch)
    assert (first.written, first.duplicates) == (5, 0)
    # the batch again (its answer was lost), with one new record: only that one is stored
    again = api["audit"].write_request_audit([*batch, _rec(t0, 9)])
    assert (again.written, again.duplicates) == (1, 5)
    got = api["admin"].read_request_audit(principal="svc-runner", **_window(t0)).records
    assert len(got) == 6 and got[:5] == batch     # each once, read back as written
    for who in ("read", "control", "train"):
        with pytest.raises(EmsError) as err:
            api[who].write_request_audit([_rec(t0, 20)])
        assert err.value.code is ErrorCode.FORBIDDEN
    for who in ("read", "audit", "control"):
        with pytest.raises(EmsError) as err:
            api[who].read_request_audit()
        assert err.value.code is ErrorCode.FORBIDDEN


def test_filters_time_range_and_cursor(api, t0) -> None:
    recs = [
        _rec(t0, 0),
        _rec(t0, 1, service="datastore", route="/runs", scope="control"),
        _rec(t0, 2, service="datastore", method="PATCH", route="/runs/{run_id}",
             resource_ids={"run_id": "S0-2023-a"}, status=200),
        _rec(t0, 3, service="datastore", method="PATCH", route="/runs/{run_id}",
             resource_ids={"run_id": "S0-2023-ab"}, status=409),
        _rec(t0, 4, service="estimator", method="DELETE", route="/models/{name}/versions/{version}",
             resource_ids={"name": "gray", "version": "3"}, scope="admin", status=204,
             principal="t-admin"),
        _rec(t0, 5, principal="anonymous", scope="control", status=401),
        _rec(t0, 6, service="gateway", status=503),
    ]
    api["audit"].write_request_audit(list(reversed(recs)))     # order of arrival: any
    api["audit"].write_request_audit([_rec(t0, -1), _rec(t0, 60)])     # outside the window
    admin = api["admin"]

    def ids(**q: object) -> list[int]:
        page = admin.read_request_audit(**(_window(t0) | q))
        return [recs.index(r) for r in page.records]

    assert ids() == list(range(7))          # in time order
    assert ids(service="datastore") == [1, 2, 3]
    assert ids(principal="t-admin") == [4]
    assert ids(method="PATCH") == [2, 3]
    assert ids(route="/runs/{run_id}") == [2, 3]
    assert ids(resource="S0-2023-a") == [2]         # a run id, not a prefix of another
    assert ids(resource="gray") == [4]              # a model: all its versions
    assert ids(resource="gray/3") == [4]
    assert ids(resource="gray%") == []              # no wildcard
    assert ids(outcome="4xx") == [3, 5]
    assert ids(outcome="2xx") == [0, 1, 2, 4]
    assert ids(outcome="5xx") == [6]
    assert ids(outcome="409") == [3]
    assert ids(start_utc=t0 + timedelta(seconds=2), end_utc=t0 + timedelta(seconds=4)) == [2, 3]
    assert ids(service="datastore", outcome="2xx") == [1, 2]
    assert ids(start_utc=t0 + timedelta(seconds=4), end_utc=t0 + timedelta(seconds=2)) == []
    # pages of two, by the cursor
    seen, cursor = [], None
    while True:
        page = admin.read_request_audit(limit=2, cursor=cursor, **_window(t0))
        seen += [recs.index(r) for r in page.records]
        cursor = page.next_cursor
        if cursor is None:
            break
    assert seen == list(range(7))


@pytest.mark.parametrize("query", [
    {"outcome": "6xx"}, {"outcome": "20"}, {"method": "GET"}, {"cursor": "abc"},
    {"limit": 0}, {"limit": 10_001}, {"service": "a b"}, {"start_utc": "2026-03-01"},
])
def test_bad_queries_are_422(api, query) -> None:
    tc = api["admin"]._http
    r = tc.get("/audit/requests", params=query, headers=api["admin"]._headers())
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")


def test_a_malformed_record_stores_nothing(api, t0) -> None:
    good = _rec(t0, 0).model_dump(mode="json")
    bad = good | {"record_id": "not-hex", "status": 99}
    tc = api["audit"]._http
    r = tc.post("/audit/requests", json={"records": [good, bad]},
                headers=api["audit"]._headers())
    assert r.status_code == 422
    assert api["admin"].read_request_audit(**_window(t0)).records == []
