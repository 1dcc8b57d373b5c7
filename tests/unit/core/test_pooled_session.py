"""The urllib3 session of URL-built clients behaves as httpx did for ServiceClient: answers,
query strings, a kept-alive connection the server dropped (sent again once), timeouts."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest

from shared.clients.base import ServiceClient
from shared.clients.transport import PooledSession
from shared.errors import NotFound, Unavailable

OK = (b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: %d\r\n"
      b"\r\n%s")
SLOW_ANSWER_S = 60.0   # a server that answers this late has not answered (daemon threads)


class RawServer:
    """A loopback HTTP/1.1 server that keeps connections alive and misbehaves on request:
    ``drop_second``: close a connection without an answer at its second request;
    ``delay_s``: wait before answering. Records every request line it read."""

    def __init__(self, *, drop_second: bool = False, delay_s: float = 0.0) -> None:
        self.drop_second, self.delay_s = drop_second, delay_s
        self.lines: list[str] = []
        self.connections = 0
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        served = 0
        with conn:
            buf = b""
            while True:
                while b"\r\n\r\n" not in buf:
                    chunk = conn.recv(65536)
                    if not chunk:
                        return
                    buf += chunk
                head, _, buf = buf.partition(b"\r\n\r\n")
                lines = head.decode().split("\r\n")
                length = next((int(h.split(":")[1]) for h in lines
                               if h.lower().startswith("content-length")), 0)
                while len(buf) < length:
                    buf += conn.recv(65536)
                body, buf = buf[:length], buf[length:]
                self.lines.append(lines[0])
                served += 1
                if self.drop_second and served == 2:
                    return   # closed without an answer
                time.sleep(self.delay_s)
                if lines[0].startswith("GET /missing"):
                    problem = b'{"title":"not found","status":404,"detail":"no such thing"}'
                    conn.sendall(b"HTTP/1.1 404 Not Found\r\nContent-Type: application/"
                                 b"problem+json\r\nContent-Length: %d\r\n\r\n%s"
                                 % (len(problem), problem))
                    continue
                answer = b'{"echo": %d}' % len(body)
                conn.sendall(OK % (len(answer), answer))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def server() -> Iterator[RawServer]:
    s = RawServer()
    yield s
    s.close()


def test_answers_bodies_and_query_strings(server: RawServer) -> None:
    client = ServiceClient(f"http://127.0.0.1:{server.port}")
    resp = client.request("POST", "/x", content='{"a": 1}',
                          headers={"Content-Type": "application/json"})
    assert resp.status_code == 200 and resp.json() == {"echo": 8}
    client.request("GET", "/y", params={"flag": True, "ids": [1, 2], "name": "a b"})
    assert server.lines[-1] == "GET /y?flag=true&ids=1&ids=2&name=a+b HTTP/1.1"
    assert server.connections == 1   # kept alive
    with pytest.raises(NotFound, match="no such thing"):
        client.request("GET", "/missing")
    client.close()


def test_a_dropped_kept_alive_connection_is_sent_again_once() -> None:
    server = RawServer(drop_second=True)
    try:
        client = ServiceClient(f"http://127.0.0.1:{server.port}")
        client.request("GET", "/one")
        assert client.request("GET", "/two").json() == {"echo": 0}   # again, new connection
        assert server.connections == 2
        # a POST is not idempotent by default: the broken connection is reported
        client.request("GET", "/three")            # second connection, its first request
        with pytest.raises(Unavailable, match="unreachable"):
            client.request("POST", "/four", content="{}",
                           headers={"Content-Type": "application/json"})
    finally:
        server.close()


def test_a_timeout_is_unavailable_and_not_repeated() -> None:
    # the server would answer after a minute: only the client's 0.2 s timeout ends the
    # request within half of it, however slow the machine (no bar on the timeout's precision)
    server = RawServer(delay_s=SLOW_ANSWER_S)
    try:
        client = ServiceClient(f"http://127.0.0.1:{server.port}", timeout_s=0.2)
        t0 = time.monotonic()
        with pytest.raises(Unavailable):
            client.request("GET", "/slow")
        assert time.monotonic() - t0 < SLOW_ANSWER_S / 2
        assert len(server.lines) == 1
    finally:
        server.close()


def test_only_http_urls() -> None:
    with pytest.raises(ValueError, match="not an http"):
        PooledSession("ftp://example.org", timeout_s=1.0)
