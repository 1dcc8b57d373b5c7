"""A virtual site in one process: the virtual building and the gateway app in front of it.

For tests and benchmarks: :func:`virtual_site` starts a :class:`VirtualBuilding` (in a thread)
serving the shipped example mapping of a protocol on a free loopback port, and the gateway
app (``services.gateway.app``, in a ``TestClient``) reading it, both on one accelerated site
clock; it yields a :class:`Site` with a typed client of the gateway.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from services.twin.field.config import accelerated
from services.twin.field.plant import VirtualPlant
from services.twin.field.runner import BuildingThread, VirtualBuilding
from shared.building import Building
from shared.clock import SiteClock
from shared.fieldmap.mapping import GatewayMapping, Protocol

SITE_TOKEN = "virtual-site-token-0123456789"
DEFAULT_START = datetime(2023, 2, 1, tzinfo=UTC)
READY_TIMEOUT_S = 120.0   # longest wall wait for every point to read good (a busy machine)


@dataclass
class Site:
    client: Any                 # shared.clients.gateway.GatewayClient over the TestClient
    http: Any                   # the TestClient (raw requests need the token header)
    building: BuildingThread    # the virtual building
    mapping: GatewayMapping
    clock: SiteClock
    start_utc: datetime
    token: str
    ts_s: float                 # the building description's step [s, site clock]

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def step_wall_s(self) -> float:
        return self.clock.wall_s(self.ts_s)

    def wait_good(self, timeout_s: float = 10.0) -> bool:
        """Until every point of the gateway's measurement is good."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.client.measurements("building").not_good():
                return True
            time.sleep(0.05)
        return False

    def wait_settled(self, timeout_s: float = 60.0) -> bool:
        """Until no driver has work pending (BACnet: every COV subscription made), so that a
        test starts from the steady state and not from the burst of subscriptions."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self.http.get("/gateway/status", headers=self.auth).json()
            if all(d["driver"].get("cov_pending", 0) == 0 for d in status["devices"]):
                return True
            time.sleep(0.1)
        return False


@contextlib.contextmanager
def virtual_site(building: Building, protocol: Protocol, data_dir: Path, *,
                 speed: float = 3600.0, engine: str = "fake", start_utc: datetime = DEFAULT_START,
                 boundary_seed: int = 5, watchdog_s: float | None = None,
                 settings: dict[str, Any] | None = None) -> Iterator[Site]:
    """The building and the gateway on an accelerated clock (boundary: the synthetic source)."""
    from fastapi.testclient import TestClient

    from services.gateway.app import GatewayPorts, create_app
    from services.gateway.settings import GatewaySettings
    from services.orchestrator.stack.processes import free_ports
    from services.twin.synthetic import SyntheticBoundarySource
    from shared.clients.gateway import GatewayClient
    from shared.fieldmap.examples import load_example
    from shared.forecast.dataset import DatasetForecast

    port, = free_ports(1)
    mapping = accelerated(load_example(protocol, building), port=port, speed=speed)
    source = SyntheticBoundarySource(building, seed=boundary_seed)
    # held until the building serves and the gateway reads every point good: a slow start
    # on a busy machine comes out of no step
    clock = SiteClock.held(speed, start_utc)

    def make() -> VirtualBuilding:
        if engine == "fake":
            from services.twin.fake import fake_engine_factory

            factory: Any = fake_engine_factory
        else:
            from services.twin.fmu_model import FmuEngineFactory

            factory = FmuEngineFactory(Path(data_dir) / "twin" / "fmu")
        plant = VirtualPlant(building, factory, source, dataset="synthetic",
                             year=start_utc.year, start_utc=start_utc, engine_kind=engine,
                             sensor_noise_sigma_k=0.0)
        return VirtualBuilding(mapping, plant, clock, watchdog_s=watchdog_s)

    gw_settings = GatewaySettings(**{
        "api_token": SITE_TOKEN, "gateway_audit_to_datastore": False,
        "gateway_start_utc": start_utc, "gateway_max_advance_wait_s": 10.0,
        "gateway_tick_s": 0.02, "data_dir": Path(data_dir), **(settings or {})})
    forecast = DatasetForecast(Path(data_dir), "synthetic", building, source=source)
    with BuildingThread(make) as vb:
        app = create_app(gw_settings, ports=GatewayPorts.from_settings(
            gw_settings, mapping=mapping, building=building, clock=clock, forecast=forecast))
        with TestClient(app) as http:
            client = GatewayClient(http=http, token=SITE_TOKEN)
            site = Site(client=client, http=http, building=vb, mapping=mapping, clock=clock,
                        start_utc=start_utc, token=SITE_TOKEN, ts_s=float(building.ocp.ts_s))
            site.wait_good(READY_TIMEOUT_S)
            site.wait_settled()
            clock.start()
            yield site
