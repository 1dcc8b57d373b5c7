"""An app served by uvicorn on a real port, in a thread of the test's process.

For tests that need a service *down* and then *up* on a port known beforehand (delivery
across an outage): ``free_port()`` first, the clients pointed at it, then ``with
ServedApp(app, port):`` while the service should answer.
"""

from __future__ import annotations

import socket
import threading
import time

import uvicorn
from fastapi import FastAPI

START_TIMEOUT_S = 60.0


def free_port() -> int:
    """A port that was free a moment ago on the loopback interface."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServedApp:
    """``app`` served on ``127.0.0.1:port`` (its lifespan run) while the ``with`` lasts."""

    def __init__(self, app: FastAPI, port: int) -> None:
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                                    log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> ServedApp:
        self.thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.server.started:    # readiness, not speed: the wait ends when it is up
            assert self.thread.is_alive(), "the server stopped while starting"
            assert time.monotonic() < deadline, "the app did not start"
            time.sleep(0.05)
        return self

    def __exit__(self, *_exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(30)
