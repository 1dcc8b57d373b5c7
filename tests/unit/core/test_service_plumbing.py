"""Every service app: problem details, auth on writes, body limit, NaN rejection."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from shared.clients.base import ServiceClient
from shared.errors import Conflict, InvalidInput, NotFound, Unavailable
from shared.schemas.base import ApiModel
from shared.service import create_service_app
from shared.settings import ServiceSettings


class Body(ApiModel):
    value_kw: float


def _app(token: str | None = None, max_body: int = 1000):
    app = create_service_app(
        service="demo",
        settings=ServiceSettings(api_token=token, max_body_bytes=max_body),
        description="test app",
    )
    state: list[float] = []

    @app.post("/things")
    def add(body: Body) -> dict:
        state.append(body.value_kw)
        return {"n": len(state)}

    @app.get("/things/{i}")
    def get(i: int) -> dict:
        if i >= len(state):
            raise NotFound(f"no thing {i}", thing=i)
        return {"value_kw": state[i]}

    @app.post("/conflict")
    def conflict() -> None:
        raise Conflict("step 3 exists with other content", step=3)

    return app, state


def test_health_and_ready() -> None:
    app, _ = _app()
    c = TestClient(app)
    assert c.get("/health").json()["service"] == "demo"
    assert c.get("/ready").json()["ready"] is True


@pytest.mark.parametrize(
    "payload", ['{"value_kw": NaN}', '{"value_kw": Infinity}', '{"value_kw": 1, "x": 2}', "{", "[]"]
)
def test_bad_bodies_are_problem_details_and_change_nothing(payload: str) -> None:
    app, state = _app()
    c = TestClient(app)
    r = c.post("/things", content=payload, headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["status"] == 422 and body["code"] == "invalid_input" and body["detail"]
    assert state == []


def test_oversized_body_is_413() -> None:
    app, state = _app(max_body=100)
    c = TestClient(app)
    r = c.post("/things", content='{"value_kw": ' + "1" * 200 + "}",
               headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "payload_too_large"
    assert state == []


def test_token_required_for_writes_only() -> None:
    app, state = _app(token="s3cret")
    c = TestClient(app)
    assert c.post("/things", json={"value_kw": 1}).status_code == 401
    assert c.post("/things", json={"value_kw": 1},
                  headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert c.get("/health").status_code == 200
    ok = c.post("/things", json={"value_kw": 1}, headers={"Authorization": "Bearer s3cret"})
    assert ok.status_code == 200 and state == [1.0]


def test_client_maps_problems_to_typed_errors() -> None:
    app, _ = _app(token="t")
    client = ServiceClient(http=TestClient(app), token="t")
    client.request("POST", "/things", json={"value_kw": 2.5})
    assert client.request("GET", "/things/0").json() == {"value_kw": 2.5}
    with pytest.raises(NotFound, match="no thing 5"):
        client.request("GET", "/things/5")
    with pytest.raises(Conflict) as err:
        client.request("POST", "/conflict")
    assert err.value.extra["step"] == 3
    with pytest.raises(InvalidInput):
        client.request("POST", "/things", json={"value_kw": "warm"})


def test_unreachable_service_is_unavailable() -> None:
    client = ServiceClient("http://127.0.0.1:9", timeout_s=0.5)
    with pytest.raises(Unavailable):
        client.request("GET", "/health")
    assert client.is_ready() is False
