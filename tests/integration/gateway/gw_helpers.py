"""Gateway test helpers: the example mappings made fast (short scan periods, loopback ports)."""

from __future__ import annotations

from typing import Any

from services.gateway.examples import load_example
from services.gateway.fieldservers import with_port
from services.gateway.mapping import GatewayMapping, Protocol, parse_mapping
from services.orchestrator.processes import free_ports
from shared.building import load_building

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
