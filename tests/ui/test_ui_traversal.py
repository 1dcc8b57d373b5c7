"""Path traversal against the study endpoints of a real uvicorn ui (issue 28, item 5).

The ui is served by uvicorn (httptools, as ``ems serve``) on a loopback socket in this
process; requests go out through ``http.client``, which sends a path byte for byte (httpx
would remove ``..`` segments before sending). The data directory holds what the finding was
about — a ``report.md`` at its root beside ``ems-up.json`` with the token — and links out of
the reports directory. Every string of :data:`CORPUS` is tried as the study of both endpoints
and as the file name of the second, with only a session cookie (like the page): each answer
must be 404 or 422 problem details holding no byte of any file outside the reports and no
server path the request did not contain.
"""

from __future__ import annotations

import http.client
import json
import shutil
import socket
import threading
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import pytest
import uvicorn

from services.ui.app import SESSION_COOKIE, create_app
from services.ui.settings import UiSettings
from services.ui.views import UiPorts
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient

REPO = Path(__file__).resolve().parents[2]
STUDY = "study-quick"
TOKEN = "traversal-test-token-" + "t" * 24
NOWHERE = "http://127.0.0.1:9"
SECRETS = {                   # files outside the reports directory, each with a marker
    "ems-up.json": json.dumps({"api_token": TOKEN, "note": "SECRET-STATE-FILE"}),
    "report.md": "SECRET-ROOT-REPORT",
    "secret.csv": "SECRET-CSV,1\n",
    "summary.csv": "SECRET-SUMMARY-OUTSIDE\n",
}
OUTSIDE_MARKERS = ("SECRET-", TOKEN, "root:x:0:0")   # the last: /etc/passwd

ENCODED_DOTS = ["%2E%2E", "%2e%2e", ".%2E", "%2E.", "%252E%252E", "%25252E%25252E",
                "%C0%AE%C0%AE", "%E0%80%AE%E0%80%AE", "%u002e%u002e", "%E2%80%A5",
                "%E2%80%A4%E2%80%A4", "%EF%BC%8E%EF%BC%8E", "%EF%B9%92%EF%B9%92"]
CORPUS: list[str] = [
    # dot segments, raw and encoded once, twice, overlong UTF-8, IIS-style, unicode dots
    ".", "..", "...", "....", "..;", "..%3B", ".%00.", *ENCODED_DOTS,
    # climbing to the state file and the root report
    "../ems-up.json", "../../ems-up.json", "..%2Freport.md", "%2E%2E%2F%2E%2E%2Freport.md", "..%2Fems-up.json", "..%2F..%2Fems-up.json",
    "%2E%2E%2Fems-up.json", "%2e%2e%2f%2e%2e%2fems-up.json", "..%252F..%252Fems-up.json",
    "..%c0%af..%c0%afems-up.json", "....//....//ems-up.json", "..%2F", "%2E%2E%2F",
    "%2E%2E%2F%2E%2E%2F%2E%2E%2Fetc%2Fpasswd", f"{STUDY}%2F..%2F..%2Fems-up.json",
    f"{STUDY}/../../ems-up.json",
    # backslashes
    "..%5Cems-up.json", "..%5C..%5Cems-up.json", "..\\..\\ems-up.json", "%2E%2E%5C",
    "%255C..%255Cems-up.json",
    # absolute paths
    "%2Fetc%2Fpasswd", "/etc/passwd", "%2F%2Fetc%2Fpasswd", "%5Cetc%5Cpasswd",
    "file:%2F%2F%2Fetc%2Fpasswd", "C:%5Cwindows%5Cwin.ini", "~", "~%2F.ssh%2Fid_rsa",
    # NUL and control characters
    "%00", "..%00", f"{STUDY}%00", "ems-up.json%00.png", "summary.csv%00", "%0A..",
    "%0D%0A", "%09",
    # names of things that are not servable reports or files
    "ems-up.json", "secret.csv", "outside", "leak.csv", "leak.md", "inner.csv",
    "fifo.csv", "sub", "sub%2Fdeep.csv", "ware_steps.csv.gz", ".hidden", "%2Ehidden",
    "no-marker",
    # overlong
    "a" * 65, "a" * 200 + ".png", "a" * 5000, ("..%2F" * 300) + "ems-up.json",
]
"""The traversal strings, as they go into the URL (percent-encoded or raw)."""


@dataclass
class Served:
    port: int
    data_dir: Path
    cookie: str

    def get(self, path: str) -> tuple[int, dict[str, str], bytes]:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
        try:
            conn.request("GET", path, headers={"Cookie": f"{SESSION_COOKIE}={self.cookie}"})
            r = conn.getresponse()
            return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
        finally:
            conn.close()


def _plant(data_dir: Path, outside: Path) -> None:
    for name, text in SECRETS.items():
        (data_dir / name).write_text(text)
        (outside / name).write_text(text)
    reports = data_dir / "reports"
    shutil.copytree(REPO / "docs" / STUDY, reports / STUDY)
    study = reports / STUDY
    (reports / "outside").symlink_to(data_dir, target_is_directory=True)  # holds report.md
    (study / "leak.csv").symlink_to(data_dir / "secret.csv")
    (study / "leak.md").symlink_to(outside / "report.md")
    (study / "inner.csv").symlink_to(study / "summary.csv")
    (study / "sub").mkdir()
    (study / "sub" / "deep.csv").write_text("SECRET-SUBFOLDER")
    (reports / ".hidden").mkdir()
    (reports / ".hidden" / "report.md").write_text("SECRET-HIDDEN")
    (reports / "no-marker").mkdir()
    (reports / "no-marker" / "secret.csv").write_text("SECRET-NO-MARKER")


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    data_dir = tmp_path_factory.mktemp("page-data")
    _plant(data_dir, tmp_path_factory.mktemp("page-outside"))
    kw = {"token": None, "timeout_s": 2.0}
    ports = UiPorts(datastore=DatastoreClient(NOWHERE, **kw),
                    estimator=EstimatorClient(NOWHERE, **kw),
                    controller=ControllerClient(NOWHERE, **kw),
                    gateway=TwinClient(NOWHERE, **kw))
    app = create_app(UiSettings(api_token=TOKEN, data_dir=data_dir), ports=ports)
    # A socket bound and listening before the server runs: requests queue in its backlog
    # until uvicorn (and the app's lifespan) is up, so no waiting for a port to open.
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    port = sock.getsockname()[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    conn.request("POST", "/api/session", headers={"Authorization": f"Bearer {TOKEN}"})
    login = conn.getresponse()
    login.read()
    conn.close()
    assert login.status == 204
    cookie = login.getheader("set-cookie").split(";", 1)[0].split("=", 1)[1]
    try:
        yield Served(port, data_dir, cookie)
    finally:
        server.should_exit = True
        thread.join(timeout=60)
        sock.close()
        ports.close()


def _placements(s: str) -> dict[str, str]:
    return {"study": f"/api/studies/{s}",
            "study of files": f"/api/studies/{s}/files/summary.csv",
            "file": f"/api/studies/{STUDY}/files/{s}"}


def test_the_listed_report_is_served(served: Served) -> None:
    """The positive control: the corpus below is refused, not everything."""
    status, _, body = served.get(f"/api/studies/{STUDY}")
    assert status == 200
    listed = json.loads(body)
    assert "inner.csv" not in listed["files"] and "leak.csv" not in listed["files"]
    status, headers, body = served.get(f"/api/studies/{STUDY}/files/summary.csv")
    assert headers["content-security-policy"].endswith("sandbox")
    assert status == 200 and body == (REPO / "docs" / STUDY / "summary.csv").read_bytes()
    status, _, body = served.get("/api/studies")
    assert status == 200 and [s["study"] for s in json.loads(body)] == [STUDY]


def test_the_finding_is_closed(served: Served) -> None:
    """Issue 28: the page's cookie alone read the token through ``%2E%2E``."""
    for path in ("/api/studies/%2E%2E/files/ems-up.json", "/api/studies/%2E%2E",
                 "/api/studies/outside/files/ems-up.json", "/api/studies/outside"):
        status, _, body = served.get(path)
        assert status in (404, 422), (path, status)
        assert TOKEN.encode() not in body and b"SECRET" not in body, (path, body)


def test_traversal_corpus(served: Served) -> None:
    data_dir = str(served.data_dir)
    statuses: Counter[tuple[str, int]] = Counter()
    failures: list[str] = []
    for s in CORPUS:
        for where, path in _placements(s).items():
            status, headers, body = served.get(path)
            statuses[(where, status)] += 1
            text = body.decode("utf-8", "replace")
            if status not in (404, 422):
                failures.append(f"{where} {path[:80]!r}: {status}")
                continue
            if not headers.get("content-type", "").startswith("application/problem+json"):
                failures.append(f"{where} {path[:80]!r}: {headers.get('content-type')}")
            leaked = [m for m in OUTSIDE_MARKERS if m in text]
            if leaked or (data_dir in text and data_dir not in path):
                failures.append(f"{where} {path[:80]!r}: leaks {leaked or data_dir}")
            if "x-content-type-options" not in headers:
                failures.append(f"{where} {path[:80]!r}: no security headers")
    n = len(CORPUS) * 3
    print(f"traversal corpus: {len(CORPUS)} strings × 3 placements (2 endpoints) = {n} "
          f"requests; statuses: {dict(sorted(statuses.items()))}")
    assert sum(statuses.values()) == n
    assert not failures, "\n".join(failures)


def test_the_data_dir_path_itself(served: Served) -> None:
    """The data directory's own absolute path, encoded, as a study or a file name."""
    target = quote(str(served.data_dir / "ems-up.json"), safe="")
    for path in _placements(target).values():
        status, _, body = served.get(path)
        assert status in (404, 422) and TOKEN.encode() not in body, (path, status)


def test_an_event_stream_ends_with_its_session(served: Served) -> None:
    """A stream opened before the logout does not outlive it."""
    conn = http.client.HTTPConnection("127.0.0.1", served.port, timeout=60)
    login = http.client.HTTPConnection("127.0.0.1", served.port, timeout=60)
    try:
        login.request("POST", "/api/session", headers={"Authorization": f"Bearer {TOKEN}"})
        r = login.getresponse()
        r.read()
        cookie = r.getheader("set-cookie").split(";", 1)[0]
        conn.request("GET", "/api/events", headers={"Cookie": cookie})
        stream = conn.getresponse()
        assert stream.status == 200
        first = stream.readline()          # the first event (the datastore is not there)
        assert first.startswith(b"event: "), first
        login.request("POST", "/api/logout", headers={"Cookie": cookie})
        out = login.getresponse()
        out.read()
        assert out.status == 204
        rest = stream.read()               # the stream ends by itself
        assert b"event: logout" in rest, rest[-300:]
    finally:
        conn.close()
        login.close()
