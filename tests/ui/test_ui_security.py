"""The ui does not leak (issue 28, item 5): sessions, logout, security headers, no paths.

In-process (FastAPI's TestClient) against ui apps whose service clients point at a closed
port: what is tested here — the login, the session store, the headers, the report listing —
never reaches another service. The traversal corpus against a real uvicorn is in
``test_ui_traversal.py``; the page under its CSP in Chromium in ``test_ui_browser.py``.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from services.ui.app import SESSION_COOKIE, create_app
from services.ui.auth import (
    STORE_FILE,
    Session,
    SessionStore,
    new_session,
    parse_session,
    session_value,
)
from services.ui.headers import PAGE_CSP, REPORT_FILE_CSP, SECURITY_HEADERS
from services.ui.reports import find_report, open_for_answer, report_index
from services.ui.settings import UiSettings
from services.ui.views import UiPorts
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.errors import NotFound

REPO = Path(__file__).resolve().parents[2]
STUDY = "study-quick"
TOKEN_A = "token-a-" + "a" * 32
TOKEN_B = "token-b-" + "b" * 32
NOWHERE = "http://127.0.0.1:9"      # the discard port: nothing answers there


# --- the session cookie (pure) ------------------------------------------------------------

def test_session_cookie_proves_the_token_without_holding_it() -> None:
    s = Session("0123456789abcdef0123456789abcdef", 2_000_000_000)
    value = session_value(TOKEN_A, s)
    assert TOKEN_A not in value and s.session_id in value
    assert parse_session(value, [TOKEN_A], now_s=1_999_999_999) == s
    assert parse_session(value, [TOKEN_A], now_s=2_000_000_001) is None      # expired
    assert parse_session(value, [TOKEN_B], now_s=0) is None                  # other token
    assert parse_session(value, [], now_s=0) is None                         # no token
    assert parse_session(value, [TOKEN_B, TOKEN_A], now_s=0) == s            # one of several
    forged = value.replace("2000000000", "2100000000")                       # longer life
    assert parse_session(forged, [TOKEN_A], now_s=0) is None
    other_id = value.replace(s.session_id, "f" * 32)                         # another id
    assert parse_session(other_id, [TOKEN_A], now_s=0) is None
    for garbage in ("garbage", "", "v1...", "v1.xyz.1.00", value + ".x", "v0" + value[2:],
                    value.upper(), "9999999999." + "0" * 64):
        assert parse_session(garbage, [TOKEN_A], now_s=0) is None, garbage


def test_two_sessions_differ() -> None:
    a, b = new_session(2_000_000_000), new_session(2_000_000_000)
    assert a.session_id != b.session_id and len(a.session_id) == 32


# --- the session store (a file every worker opens) ----------------------------------------

def test_session_store_is_shared_by_workers_and_revokes_one(tmp_path: Path) -> None:
    worker_1, worker_2 = SessionStore.in_data_dir(tmp_path), SessionStore.in_data_dir(tmp_path)
    one, two = new_session(2_000_000_000), new_session(2_000_000_000)
    assert not worker_1.is_active(one)                  # no file yet: nobody logged in
    worker_1.add(one, now_s=1_000)
    worker_1.add(two, now_s=1_000)
    assert worker_2.is_active(one) and worker_2.is_active(two)
    assert worker_2.revoke(one)                         # logout served by the other worker
    assert not worker_1.is_active(one) and worker_1.is_active(two)
    assert not worker_1.revoke(one)                     # a second logout: nothing to end
    path = tmp_path / STORE_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert one.session_id.encode() not in path.read_bytes()   # digests, not session ids
    old = Session("e" * 32, 1_500)
    worker_1.add(old, now_s=1_000)
    worker_1.add(new_session(2_000_000_000), now_s=1_600)     # a login forgets the expired
    assert not worker_2.is_active(old)


def test_a_lost_store_ends_every_session(tmp_path: Path) -> None:
    store = SessionStore.in_data_dir(tmp_path)
    s = new_session(2_000_000_000)
    store.add(s, now_s=0)
    (tmp_path / STORE_FILE).unlink()
    assert not store.is_active(s)     # an allowlist fails closed


# --- apps ----------------------------------------------------------------------------------

def _ports() -> UiPorts:
    kw = {"token": None, "timeout_s": 2.0}
    return UiPorts(datastore=DatastoreClient(NOWHERE, **kw),
                   estimator=EstimatorClient(NOWHERE, **kw),
                   controller=ControllerClient(NOWHERE, **kw), gateway=TwinClient(NOWHERE, **kw))


@pytest.fixture(scope="module")
def ports() -> Iterator[UiPorts]:
    p = _ports()
    yield p
    p.close()


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    shutil.copytree(REPO / "docs" / STUDY, tmp_path / "reports" / STUDY)
    return tmp_path


def _app(data_dir: Path, ports: UiPorts, token: str | None = TOKEN_A, **kw: object) -> FastAPI:
    return create_app(UiSettings(api_token=token, data_dir=data_dir, **kw), ports=ports)


@pytest.fixture
def client(data_dir: Path, ports: UiPorts) -> Iterator[TestClient]:
    with TestClient(_app(data_dir, ports)) as c:
        yield c


def _login(c: TestClient, token: str = TOKEN_A) -> str:
    r = c.post("/api/session", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 204, r.text
    return r.cookies[SESSION_COOKIE]


def _reads(c: TestClient, cookie: str) -> int:
    """A read with only this cookie (no bearer header): its status."""
    c.cookies.clear()
    c.cookies.set(SESSION_COOKIE, cookie)
    return c.get(f"/api/studies/{STUDY}").status_code


# --- headers ----------------------------------------------------------------------------------

def _assert_security_headers(r: httpx.Response, what: str) -> None:
    for name, value in SECURITY_HEADERS.items():
        if name != "Content-Security-Policy":
            assert r.headers.get(name) == value, (what, name, r.headers.get(name))
    csp = r.headers.get("content-security-policy", "")
    assert "frame-ancestors 'none'" in csp and "default-src" in csp, (what, csp)
    assert "'unsafe-inline'" not in csp.split("style-src")[0], (what, csp)   # no inline script


def test_every_kind_of_answer_has_the_security_headers(client: TestClient,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    bearer = {"Authorization": f"Bearer {TOKEN_A}"}
    answers = {
        "page": client.get("/"),
        "script": client.get("/static/app.js"),
        "vendored library": client.get("/static/vendor/uPlot.iife.min.js"),
        "missing static file": client.get("/static/nope.js"),
        "session": client.get("/api/session"),
        "unauthenticated read": client.get("/api/studies"),
        "read": client.get("/api/studies", headers=bearer),
        "report file": client.get(f"/api/studies/{STUDY}/files/summary.csv", headers=bearer),
        "unknown path": client.get("/nope"),
        "wrong method": client.delete("/api/session", headers=bearer),
        "guard's 401": client.post("/api/session", headers={"Authorization": "Bearer x"}),
        "guard's 413": client.post("/api/session", headers={**bearer,
                                                            "Content-Length": str(10**9)}),
        "guard's 415": client.post("/api/session", headers={**bearer,
                                                            "Content-Type": "text/plain"},
                                   content=b"x"),
        "invalid name": client.get("/api/studies/bad%20name", headers=bearer),
        "openapi": client.get("/openapi.json"),
        "health": client.get("/health"),
    }
    expected = {"page": 200, "script": 200, "vendored library": 200, "missing static file": 404,
                "session": 200, "unauthenticated read": 401, "read": 200, "report file": 200,
                "unknown path": 404, "wrong method": 405, "guard's 401": 401,
                "guard's 413": 413, "guard's 415": 415, "invalid name": 422, "openapi": 200,
                "health": 200}
    for what, r in answers.items():
        assert r.status_code == expected[what], (what, r.status_code, r.text[:200])
        _assert_security_headers(r, what)
    assert answers["page"].headers["content-security-policy"] == PAGE_CSP
    assert answers["report file"].headers["content-security-policy"] == REPORT_FILE_CSP
    for what in ("session", "read", "unauthenticated read"):
        assert answers[what].headers["cache-control"] == "no-store", what
    # an unexpected error (which must not happen) leaves with them too, and no traceback
    from services.ui.views import UiBackend

    def boom(self: UiBackend) -> list:
        raise RuntimeError(f"broken at {client.app.state.settings.data_dir}")

    monkeypatch.setattr(UiBackend, "studies", boom)
    with TestClient(client.app, raise_server_exceptions=False) as c:
        r = c.get("/api/studies", headers=bearer)
    assert r.status_code == 500
    _assert_security_headers(r, "500")
    assert str(client.app.state.settings.data_dir) not in r.text


def test_the_page_has_no_inline_script_or_style() -> None:
    """What the CSP forbids is not in the page: no inline script or handler, no style
    attribute, no element the page would need 'unsafe-inline' for."""
    static = REPO / "services" / "ui" / "static"
    html = (static / "index.html").read_text()
    scripts = re.findall(r"<script\b[^>]*>(.*?)</script>", html, flags=re.S)
    assert scripts and all(s.strip() == "" for s in scripts)
    assert all(re.search(r'src="/static/', tag) for tag in re.findall(r"<script\b[^>]*>", html))
    assert not re.search(r"\son[a-z]+\s*=", html) and "style=" not in html
    assert "<style" not in html
    js = (static / "app.js").read_text()
    assert "innerHTML" not in js and 'setAttribute("style"' not in js
    assert "eval(" not in js and "new Function" not in js


def test_no_interactive_docs_from_a_cdn(client: TestClient) -> None:
    assert client.get("/docs").status_code == 404 and client.get("/redoc").status_code == 404
    assert client.get("/openapi.json").status_code == 200


# --- cookies, login, logout ---------------------------------------------------------------

def test_the_session_cookie_flags(data_dir: Path, ports: UiPorts) -> None:
    with TestClient(_app(data_dir, ports)) as c:
        plain = c.post("/api/session", headers={"Authorization": f"Bearer {TOKEN_A}"})
    cookie = plain.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and "Path=/" in cookie
    assert "Secure" not in cookie and TOKEN_A not in cookie
    with TestClient(_app(data_dir, ports), base_url="https://testserver") as c:   # over TLS
        tls = c.post("/api/session", headers={"Authorization": f"Bearer {TOKEN_A}"})
        assert "Secure" in tls.headers["set-cookie"]
        out = c.post("/api/logout")
        assert "Secure" in out.headers["set-cookie"]
    with TestClient(_app(data_dir, ports, ui_cookie_secure=True)) as c:        # behind TLS
        proxied = c.post("/api/session", headers={"Authorization": f"Bearer {TOKEN_A}"})
        assert "Secure" in proxied.headers["set-cookie"]


def test_logout_ends_the_session_and_clears_the_cookie(client: TestClient) -> None:
    cookie = _login(client)
    client.cookies.clear()
    other = _login(client)                     # a second login, another browser
    client.cookies.clear()
    assert _reads(client, cookie) == 200
    assert client.get("/api/session").json() == {"auth_required": True, "authenticated": True}
    r = client.post("/api/logout")             # no bearer: the cookie is the credential
    assert r.status_code == 204
    cleared = r.headers["set-cookie"]
    assert cleared.startswith(f"{SESSION_COOKIE}=") and "Max-Age=0" in cleared
    assert "HttpOnly" in cleared and "SameSite=strict" in cleared
    # the browser dropped the cookie; a copy of it is refused server-side from now on
    assert _reads(client, cookie) == 401
    assert client.get("/api/session").json() == {"auth_required": True, "authenticated": False}
    assert _reads(client, other) == 200        # the other session lives on
    client.cookies.clear()
    assert client.post("/api/logout").status_code == 204      # nothing to end: still 204
    forged = cookie[:-1] + ("0" if cookie[-1] != "0" else "1")
    client.cookies.set(SESSION_COOKIE, forged)
    assert client.post("/api/logout").status_code == 204
    assert _reads(client, other) == 200        # a forged cookie ends nothing


def test_a_login_ends_the_session_it_replaces(client: TestClient) -> None:
    first = _login(client)
    client.cookies.set(SESSION_COOKIE, first)
    second = _login(client)
    assert second != first
    assert _reads(client, first) == 401 and _reads(client, second) == 200


def test_a_session_dies_with_its_token(data_dir: Path, ports: UiPorts) -> None:
    """Rotated: the same data directory (the same session store), another token."""
    with TestClient(_app(data_dir, ports, TOKEN_A)) as a:
        cookie = _login(a)
        assert _reads(a, cookie) == 200
    with TestClient(_app(data_dir, ports, TOKEN_B)) as b:
        assert _reads(b, cookie) == 401
        assert b.get("/api/session").json()["authenticated"] is False
        assert b.post("/api/session", headers={"Authorization": f"Bearer {TOKEN_A}"}
                      ).status_code == 401                       # nor can the old one log in
    with TestClient(_app(data_dir, ports, None)) as open_ui:   # no token: open, no sessions
        assert open_ui.get("/api/session").json() == {"auth_required": False,
                                                      "authenticated": True}
        r = open_ui.post("/api/session")
        assert r.status_code == 204 and "set-cookie" not in r.headers


def test_logout_reaches_every_worker(data_dir: Path, ports: UiPorts) -> None:
    """Two ui apps on one data directory stand for two uvicorn workers: they share nothing
    but the session store's file."""
    with TestClient(_app(data_dir, ports)) as w1, TestClient(_app(data_dir, ports)) as w2:
        cookie = _login(w1)
        assert _reads(w2, cookie) == 200
        w2.cookies.set(SESSION_COOKIE, cookie)
        assert w2.post("/api/logout").status_code == 204
        assert _reads(w1, cookie) == 401 and _reads(w2, cookie) == 401


def test_logout_in_the_openapi_document(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    op = doc["paths"]["/api/logout"]["post"]
    assert op["security"] == [] and "401" not in op["responses"]   # no bearer token needed
    assert "security" in doc["paths"]["/api/session"]["post"]
    files = doc["paths"]["/api/studies/{study}/files/{name}"]["get"]["responses"]["200"]
    assert "image/png" in files["content"] and "text/csv" in files["content"]


# --- the report listing ---------------------------------------------------------------------

def test_only_listed_reports_and_their_regular_files_are_served(data_dir: Path,
                                                               tmp_path_factory:
                                                               pytest.TempPathFactory) -> None:
    reports = data_dir / "reports"
    outside = tmp_path_factory.mktemp("outside")
    (outside / "report.md").write_text("OUTSIDE")
    (outside / "secret.csv").write_text("OUTSIDE-SECRET")
    (reports / "linked").symlink_to(outside, target_is_directory=True)
    (reports / STUDY / "secret.csv").symlink_to(outside / "secret.csv")
    (reports / STUDY / "inner.csv").symlink_to(reports / STUDY / "summary.csv")
    os.mkfifo(reports / STUDY / "fifo.csv")
    (reports / STUDY / "sub").mkdir()
    (reports / STUDY / "sub" / "deep.csv").write_text("x")
    (reports / "no-marker").mkdir()
    (reports / ".hidden").mkdir()
    (reports / ".hidden" / "report.md").write_text("x")
    (reports / "flat.md").write_text("x")
    (reports / "marker-link").mkdir()
    (reports / "marker-link" / "report.md").symlink_to(outside / "report.md")
    index = report_index(reports)
    assert list(index) == [STUDY]
    files = index[STUDY].files
    expected = {p.name for p in (REPO / "docs" / STUDY).iterdir()
                if p.suffix in (".png", ".svg", ".csv", ".md", ".json")}
    assert files == expected          # no link, FIFO, folder or .gz
    assert index[STUDY].figures == ["monthly_metrics.png", "ware_boxen.png"]
    assert report_index(data_dir / "nothing-here") == {}


def test_a_file_swapped_for_a_link_after_the_listing_is_not_followed(data_dir: Path,
                                                                    tmp_path_factory:
                                                                    pytest.TempPathFactory
                                                                    ) -> None:
    reports = data_dir / "reports"
    secret = tmp_path_factory.mktemp("outside") / "secret"
    secret.write_text("OUTSIDE-SECRET")
    report = find_report(reports, STUDY)       # listed: summary.csv is a regular file
    (reports / STUDY / "summary.csv").unlink()
    (reports / STUDY / "summary.csv").symlink_to(secret)
    with pytest.raises(NotFound) as exc:
        open_for_answer(reports, report, "summary.csv")
    assert str(secret) not in str(exc.value) and str(data_dir) not in str(exc.value)
    (reports / STUDY / "summary.csv").unlink()
    os.mkfifo(reports / STUDY / "summary.csv")                 # a FIFO does not hang open()
    with pytest.raises(NotFound):
        open_for_answer(reports, report, "summary.csv")
    shutil.rmtree(reports / STUDY)
    (reports / STUDY).symlink_to(secret.parent, target_is_directory=True)   # the folder too
    with pytest.raises(NotFound):
        open_for_answer(reports, report, "report.md")


def test_report_answers_name_no_server_path(client: TestClient) -> None:
    bearer = {"Authorization": f"Bearer {TOKEN_A}"}
    data_dir = str(client.app.state.settings.data_dir)
    for path in ("/api/studies/nope", f"/api/studies/{STUDY}/files/nope.png",
                 "/api/studies/nope/files/summary.csv"):
        r = client.get(path, headers=bearer)
        assert r.status_code == 404 and r.headers["content-type"].startswith(
            "application/problem+json"), path
        assert data_dir not in r.text and "reports" not in r.json()["detail"], r.text
    ok = client.get(f"/api/studies/{STUDY}/files/summary.csv", headers=bearer)
    assert ok.content == (REPO / "docs" / STUDY / "summary.csv").read_bytes()
    assert ok.headers["content-type"] == "text/csv; charset=utf-8"
    assert ok.headers["content-length"] == str(len(ok.content))
