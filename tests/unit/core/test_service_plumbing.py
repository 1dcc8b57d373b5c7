"""Every service app: problem details, auth on writes, body limit, NaN rejection."""

from __future__ import annotations

import sys
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from shared.auth import Requires, Scope
from shared.clients.base import ServiceClient
from shared.errors import Conflict, InvalidInput, NotFound, Unavailable
from shared.schemas.base import ApiModel
from shared.service import PUBLIC, create_service_app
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


class BrokenOnce:
    """A transport whose first ``failures`` requests die the way a closed keep-alive one does."""

    def __init__(self, failures: int, error: type[httpx.TransportError] = httpx.ReadError) -> None:
        self.failures, self.error, self.seen = failures, error, []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.seen.append(request.method)
        if len(self.seen) <= self.failures:
            raise self.error("[Errno 104] Connection reset by peer", request=request)
        return httpx.Response(200, json={"ok": True})


def _client(transport: BrokenOnce) -> ServiceClient:
    http = httpx.Client(base_url="http://svc", transport=httpx.MockTransport(transport))
    return ServiceClient(http=http)


@pytest.mark.parametrize(("method", "idempotent", "sent"), [
    ("GET", None, 2), ("PUT", None, 2), ("POST", True, 2),      # sent again once
    ("POST", None, 1), ("DELETE", None, 1), ("GET", False, 1),  # not repeated
])
def test_a_broken_connection_repeats_idempotent_requests_once(
        method: str, idempotent: bool | None, sent: int) -> None:
    transport = BrokenOnce(failures=1)
    client = _client(transport)
    if sent == 2:
        assert client.request(method, "/x", idempotent=idempotent).json() == {"ok": True}
    else:
        with pytest.raises(Unavailable, match="Connection reset by peer"):
            client.request(method, "/x", idempotent=idempotent)
    assert transport.seen == [method] * sent


def test_a_connection_broken_twice_or_refused_is_unavailable() -> None:
    twice = BrokenOnce(failures=2, error=httpx.RemoteProtocolError)
    with pytest.raises(Unavailable):
        _client(twice).request("GET", "/x")
    assert len(twice.seen) == 2
    refused = BrokenOnce(failures=1, error=httpx.ConnectError)
    with pytest.raises(Unavailable):
        _client(refused).request("GET", "/x")
    assert len(refused.seen) == 1                  # a down service is not asked again here


# ---- issue #11: what the OpenAPI document says, and 405 / 415 / relayed errors -----------

def test_undeclared_method_is_405_problem_with_every_allowed_method() -> None:
    app, _ = _app()

    @app.get("/things")
    def list_things() -> list:
        return []

    c = TestClient(app)
    for method in ("DELETE", "PATCH", "TRACE", "OPTIONS"):
        r = c.request(method, "/things")
        assert r.status_code == 405
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.headers["allow"] == "GET, POST"           # both routes of the path
        assert r.json()["code"] == "method_not_allowed"


def test_a_body_that_is_not_json_is_415_and_changes_nothing() -> None:
    app, state = _app()
    c = TestClient(app)
    r = c.post("/things", content="value_kw=1", headers={"Content-Type": "text/plain"})
    assert r.status_code == 415 and r.json()["code"] == "unsupported_media_type"
    assert c.post("/things", content='{"value_kw": 1}',
                  headers={"Content-Type": "application/json; charset=utf-8"}).status_code == 200
    assert state == [1.0]


def test_an_unreadable_body_is_422() -> None:
    app, state = _app()
    r = TestClient(app).post("/things", content=b"\xff\xfe{", headers={
        "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["code"] == "invalid_input"
    assert state == []


def test_an_error_relayed_from_another_service_keeps_this_answers_members() -> None:
    """The estimator and controller answered a 500 (KeyError 'instance') when they passed on
    a 404 of the datastore or twin, whose problem carried its own status and instance."""
    app, _ = _app()

    @app.get("/relay")
    def relay() -> None:
        upstream = ServiceClient(http=TestClient(_app()[0]))
        upstream.request("GET", "/things/7")           # 404 from the other app

    r = TestClient(app).get("/relay")
    assert r.status_code == 404
    assert r.json()["instance"] == "/relay" and r.json()["thing"] == 7


def _operations(schema: dict):
    for path, item in schema["paths"].items():
        for method, op in item.items():
            yield path, method.upper(), op


@pytest.mark.parametrize("service", ["datastore", "estimator", "twin", "controller"])
def test_every_operation_declares_its_error_answers_as_problem_details(service: str,
                                                                        tmp_path) -> None:
    from services.controller.app import create_app as controller
    from services.controller.settings import ControllerSettings
    from services.datastore.app import create_app as datastore
    from services.datastore.settings import DatastoreSettings
    from services.estimator.app import create_app as estimator
    from services.estimator.settings import EstimatorSettings
    from services.twin.app import create_app as twin
    from services.twin.settings import TwinSettings

    make = {"datastore": (datastore, DatastoreSettings), "estimator": (estimator,
            EstimatorSettings), "twin": (twin, TwinSettings),
            "controller": (controller, ControllerSettings)}[service]
    schema = make[0](make[1](data_dir=tmp_path, api_token="t")).openapi()
    assert schema["components"]["securitySchemes"]["bearerAuth"]["scheme"] == "bearer"
    assert "ProblemDetails" in schema["components"]["schemas"]
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    for path, method, op in _operations(schema):
        codes = set(op["responses"])
        # issue 28: every operation but /health needs a token with a scope, reads too
        guarded = path != "/health"
        assert ({"401", "403"} <= codes) == guarded, (path, method)
        assert (op.get("security") == []) == (not guarded), (path, method)
        if guarded:
            assert len(op["security"][0]["bearerAuth"]) == 1, (path, method)
        if "{" in path:
            assert "404" in codes, (path, method)
        if "requestBody" in op:
            assert {"413", "415", "422"} <= codes, (path, method)
        if path not in ("/health", "/ready") and service != "twin":
            assert "503" in codes, (path, method)
        for code, response in op["responses"].items():
            if code.startswith(("4", "5")) and path != "/ready":
                assert response["content"] == {"application/problem+json": {
                    "schema": {"$ref": "#/components/schemas/ProblemDetails"}}}, (path, code)
    assert "405" in schema["info"]["description"]


def test_services_are_served_on_uvloop_and_httptools() -> None:
    """``uvicorn_command`` leaves loop and HTTP parser on ``auto``: with uvicorn[standard]
    installed that is uvloop and httptools (issue 13), not asyncio and h11."""
    import uvicorn.config
    from uvicorn.protocols.http.auto import AutoHTTPProtocol
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    from services.orchestrator.stack.processes import default_specs, uvicorn_command

    cmd = uvicorn_command(default_specs()[0], "127.0.0.1")
    assert "--loop" not in cmd and "--http" not in cmd
    factory = uvicorn.config.Config(app=None).get_loop_factory()
    assert factory is not None and factory.__module__.startswith("uvloop")
    assert AutoHTTPProtocol is HttpToolsProtocol


def test_a_model_answer_is_the_body_fastapi_would_send() -> None:
    """``json_response`` (the per-step endpoints) sends what the route's response model would."""
    from shared.schemas.gateway import Inputs
    from shared.service import json_response

    app = create_service_app(service="t", settings=ServiceSettings(), description="t")
    inputs = Inputs(step=3, q_heat_kw=[1.5, 0.0], q_cool_kw=[-2.25, 0.0, 0.0], p_bat_kw=1e-7,
                    p_chp_kw=0.0)

    @app.get("/framework", response_model=Inputs)
    def framework() -> Inputs:
        return inputs

    @app.get("/once", response_model=Inputs)
    def once() -> object:
        return json_response(inputs)

    with TestClient(app) as tc:
        a, b = tc.get("/framework"), tc.get("/once")
    assert a.status_code == b.status_code == 200
    assert a.headers["content-type"] == b.headers["content-type"] == "application/json"
    assert a.content == b.content


def test_problem_details_name_no_server_directory(tmp_path: Path) -> None:
    """A domain error may name a file (the CLI shows it); the HTTP answer says which kind of
    directory instead of where it is: the data dir, the installed code, Python's, the home
    and temporary directories (issue 28)."""
    data_dir = tmp_path / "data"
    code = Path(__file__).resolve().parents[3]
    app = create_service_app(service="demo", description="test app",
                             settings=ServiceSettings(data_dir=data_dir))

    @app.get("/dataset")
    def dataset() -> None:
        raise NotFound(f"data set 'x' has no year 2023 in {data_dir}",
                       file=str(data_dir / "datasets" / "x.parquet"),
                       tried=[f"{code}/shared/data/building.yaml", f"{sys.prefix}/lib"])

    @app.get("/near")
    def near() -> None:
        raise InvalidInput(f"{data_dir}-old/x and {data_dir}x are other directories")

    c = TestClient(app)
    body = c.get("/dataset").json()
    assert body["detail"] == "data set 'x' has no year 2023 in <data dir>"
    assert body["file"] == "<data dir>/datasets/x.parquet"
    assert body["tried"] == ["<install dir>/shared/data/building.yaml", "<python>/lib"]
    text = c.get("/dataset").text
    assert str(tmp_path) not in text and str(code) not in text
    # a longer name that merely starts like the data directory is not it
    detail = c.get("/near").json()["detail"]
    assert "<data dir>" not in detail and f"{data_dir.name}-old/x and " in detail
    assert detail.endswith(f"{data_dir.name}x are other directories")


def test_an_open_write_path_is_left_to_the_app() -> None:
    app = create_service_app(service="demo", description="test app",
                             settings=ServiceSettings(api_token="s3cret"),
                             open_writes=frozenset({"/logout"}))

    @app.post("/logout", status_code=204, openapi_extra=PUBLIC)
    def logout() -> None:
        return None

    @app.post("/other", status_code=204, dependencies=[Requires(Scope.CONTROL)])
    def other() -> None:
        return None

    c = TestClient(app)
    assert c.post("/logout").status_code == 204
    assert c.post("/other").status_code == 401
    doc = c.get("/openapi.json").json()
    assert doc["paths"]["/logout"]["post"]["security"] == []
    assert doc["paths"]["/other"]["post"]["security"] == [{"bearerAuth": ["control"]}]


@pytest.mark.parametrize(("wait_s", "header"), [(2.4, "3"), (0, "0"), (None, None)])
def test_a_503_that_says_when_carries_retry_after(wait_s: float | None,
                                                   header: str | None) -> None:
    """An error with ``retry_after_s`` tells a generic HTTP client too (whole seconds, up)."""
    app, _ = _app()

    @app.post("/busy")
    def busy() -> None:
        extra = {} if wait_s is None else {"retry_after_s": wait_s}
        raise Unavailable("the training is still running", **extra)

    r = TestClient(app).post("/busy")
    assert r.status_code == 503
    assert r.headers.get("retry-after") == header
    if wait_s is not None:
        assert r.json()["retry_after_s"] == wait_s


def test_a_conflict_with_retry_after_s_has_no_retry_after_header() -> None:
    """``Retry-After`` is for 503 and 429 (RFC 9110): a 409 keeps it in the body only."""
    app, _ = _app()

    @app.post("/later")
    def later() -> None:
        raise Conflict("the next boundary is 40 s away", retry_after_s=40.0)

    r = TestClient(app).post("/later")
    assert r.status_code == 409 and "retry-after" not in r.headers


@pytest.mark.parametrize(("body", "named"), [
    ({"code": "unavailable", "detail": "datastore unreachable", "service": "datastore"},
     "datastore"),                                     # relayed: the one that was away
    ({"code": "unavailable", "detail": "starting"}, "controller"),   # its own 503
    ({"detail": "boom"}, "controller"),                # a 500
])
def test_a_503_names_the_service_that_was_away(body: dict, named: str) -> None:
    status = 500 if "code" not in body else 503
    http = httpx.Client(base_url="http://svc", transport=httpx.MockTransport(
        lambda request: httpx.Response(status, json=body)))
    client = ServiceClient(http=http)
    client.service = "controller"
    with pytest.raises(Unavailable) as caught:
        client.request("POST", "/cycles")
    assert caught.value.extra["service"] == named


def test_an_unreachable_service_is_named() -> None:
    client = _client(BrokenOnce(failures=1, error=httpx.ConnectError))
    with pytest.raises(Unavailable) as caught:
        client.request("GET", "/x")
    assert caught.value.extra["service"] == client.service
