"""Gateway test helpers: the example mappings made fast (short scan periods, loopback ports)."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Coroutine
from typing import Any, TypeVar

from services.orchestrator.stack.processes import free_ports
from services.twin.field.fieldservers import with_port
from shared.building import load_building
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import GatewayMapping, Protocol, parse_mapping

TOKEN = "gateway-test-token-0123456789"


def fast_mapping(protocol: Protocol, *, port: int | None = None, scan_s: float = 0.05,
                 timeout_s: float = 0.3, alive_stale_s: float = 0.6,
                 **top: Any) -> GatewayMapping:
    """The shipped example of ``protocol`` on a free port, polled every ``scan_s``."""
    m = load_example(protocol)
    dev = m.devices[0].id
    m = with_port(m, dev, port or free_ports(1)[0])
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    data["devices"][0].update(scan_period_s=scan_s, timeout_s=timeout_s, retries=0)
    for p in data["points"]:
        if p["kind"] == "alive_counter":
            p["stale_after_s"] = alive_stale_s
    data.update(top)
    return parse_mapping(data, load_building())


T = TypeVar("T")


class LoopThread:
    """An event loop in a thread: servers that outlive one test (an asyncua server takes ~4 s
    to build its address space) and coroutines run on it from synchronous tests."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="test-loop",
                                        daemon=True)
        self._thread.start()

    def run(self, coro: Coroutine[Any, Any, T], timeout_s: float = 60.0) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5.0)
        self.loop.close()
