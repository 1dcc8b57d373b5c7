"""The virtual building over BACnet/IP, seen with a plain bacpypes3 client (not the gateway).

Its objects serve the plant's values; its set-points are commandable: the EMS's command at
priority 8 overrides the PLC's own program, which commands the local thermostat's values at
16, and relinquishing 8 hands the point back to 16 — what the plant then applies; the faults
look as specified for a UDP device.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from bacpypes3.apdu import AbortPDU, ErrorRejectAbortNack
from bacpypes3.app import Application
from bacpypes3.basetypes import PropertyIdentifier
from bacpypes3.local.device import DeviceObject
from bacpypes3.local.networkport import NetworkPortObject
from bacpypes3.pdu import Address
from bacpypes3.primitivedata import Null, ObjectIdentifier

from services.orchestrator.stack.processes import free_ports
from services.twin.fake import fake_engine_factory
from services.twin.field.config import accelerated
from services.twin.field.plant import Mode, VirtualPlant, local_thermostat
from services.twin.field.runner import BuildingThread, Fault, VirtualBuilding
from services.twin.synthetic import SyntheticBoundarySource
from shared.building import Building
from shared.clock import SiteClock
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import BacnetAddress, GatewayMapping, Protocol

START = datetime(2023, 2, 1, tzinfo=UTC)
SPEED = 3600.0      # one step per 0.5 s
FLOAT32_REL = 1e-6  # a BACnet REAL is a float32


class Client:
    """A bacpypes3 application of its own on an ephemeral loopback port."""

    def __init__(self, mapping: GatewayMapping) -> None:
        device = DeviceObject(objectIdentifier=("device", 4000001), objectName="test-client",
                              vendorIdentifier=999, apduTimeout=500, numberOfApduRetries=0)
        port = NetworkPortObject("127.0.0.1:0", objectIdentifier=("network-port", 1),
                                 objectName="NetworkPort-1", networkNumber=0,
                                 networkNumberQuality="unknown")
        self.app = Application.from_object_list([device, port])
        self.m = mapping
        d = mapping.devices[0]
        self.peer = Address(f"{d.host}:{d.port}")

    def _obj(self, pid: str) -> ObjectIdentifier:
        a = self.m.point(pid).address
        assert isinstance(a, BacnetAddress)
        return ObjectIdentifier((a.object_type, a.instance))

    async def read(self, pid: str, prop: str = "present-value") -> Any:
        return await self.app.read_property(self.peer, self._obj(pid), PropertyIdentifier(prop))

    async def value(self, pid: str) -> float:
        return self.m.point(pid).to_eng(float(await self.read(pid)))

    async def write(self, pid: str, value: Any, priority: int = 8) -> None:
        p = self.m.point(pid)
        raw = value if isinstance(value, Null | str) else p.to_raw(value)
        await self.app.write_property(self.peer, self._obj(pid), PropertyIdentifier("present-value"),
                                      raw, priority=priority)

    async def slots(self, pid: str) -> list[float | None]:
        pa = await self.read(pid, "priority-array")
        return [None if pv.null is not None else float(getattr(pv, pv._choice)) for pv in pa]

    def close(self) -> None:
        self.app.close()


@pytest.fixture
def site(building: Building) -> Iterator[tuple[BuildingThread, GatewayMapping]]:
    port, = free_ports(1)
    mapping = accelerated(load_example(Protocol.bacnet_ip, building), port=port, speed=SPEED)

    def make() -> VirtualBuilding:
        plant = VirtualPlant(building, fake_engine_factory, SyntheticBoundarySource(building, seed=5),
                             dataset="synthetic", year=2023, start_utc=START, engine_kind="fake")
        return VirtualBuilding(mapping, plant, SiteClock.accelerated(SPEED, START),
                               watchdog_s=1.0, anchor_clock=True)

    with BuildingThread(make) as bt:
        yield bt, mapping


def test_ems_at_8_overrides_the_local_program_at_16_and_relinquish_hands_back(site, building):
    bt, mapping = site
    zone = building.zone_names[building.building_idx[0]]
    q = f"q_heat_kw[{zone}]"

    async def session() -> dict[str, Any]:
        c = Client(mapping)
        try:
            plant = bt.building.plant
            k = plant.step_index
            got = await c.value(f"theta_degc[{zone}]")
            if plant.step_index == k:
                assert got == pytest.approx(plant.values()[f"theta_degc[{zone}]"], rel=FLOAT32_REL)
            with pytest.raises(ErrorRejectAbortNack):     # a measurement is not written
                await c.write(f"theta_degc[{zone}]", 1.0)
            for i in range(10):                             # the EMS in control
                await c.write("heartbeat", float(i + 1))
                await c.write("enable", "active")
                await c.write(q, 55.0)
                await asyncio.sleep(0.1)
            assert bt.state().mode is Mode.ems
            slots = await c.slots(q)
            assert slots[7] == 55.0 and slots[15] is not None   # EMS at 8, the PLC's own at 16
            assert [i + 1 for i, v in enumerate(slots) if v is not None] == [8, 16]
            assert await c.value(q) == 55.0
            assert await c.value(f"delivered.q_heat_kw[{zone}]") == pytest.approx(55.0)
            # relinquish 8: the local program's command is in force, and the plant applies it
            await c.write(q, Null(()))
            local = None
            for i in range(20):
                await c.write("heartbeat", float(100 + i))
                k = plant.step_index
                slots, present = await c.slots(q), await c.value(q)
                if plant.step_index == k:   # read within one step
                    assert slots[7] is None and present == slots[15]
                    local = (k, present)
                await asyncio.sleep(0.1)
            assert local is not None
            return {"local": local}
        finally:
            c.close()

    out = asyncio.run(session())
    k, present = out["local"]
    deadline = time.monotonic() + 5.0       # step k ends within a step (0.5 s)
    while not any(s.step == k for s in bt.building.logs) and time.monotonic() < deadline:
        time.sleep(0.05)
    log = next(s for s in bt.building.logs if s.step == k)
    assert log.mode is Mode.ems                       # still enabled, heartbeat alive
    assert log.applied[q] == pytest.approx(present, rel=FLOAT32_REL)
    # the PLC's program is the local thermostat of the temperatures measured at k
    want = local_thermostat(building, np.asarray(log.theta_degc))[q]
    assert present == pytest.approx(want, rel=FLOAT32_REL, abs=1e-6)
    field = bt.state().field_bus
    assert field["writes_by_priority"]["8"] >= 31 and set(field["writes_by_priority"]) == {"8"}


def test_bacnet_faults_zeros_hang_and_back(site, building):
    bt, mapping = site
    zone = building.zone_names[0]
    theta = f"theta_degc[{zone}]"

    async def read(pid: str) -> float:
        c = Client(mapping)
        try:
            return await c.value(pid)
        finally:
            c.close()

    async def restart_time() -> Any:
        c = Client(mapping)
        try:
            return await c.app.read_property(c.peer, ObjectIdentifier(
                ("device", mapping.devices[0].bacnet.device_instance)),
                PropertyIdentifier("time-of-device-restart"))
        finally:
            c.close()

    assert asyncio.run(read(theta)) != 0.0
    before = asyncio.run(restart_time())
    bt.inject(Fault.zeros)              # a restarted PLC without its program
    assert asyncio.run(read(theta)) == 0.0 and asyncio.run(read("alive_counter")) == 0.0
    assert asyncio.run(restart_time()) != before
    bt.inject(Fault.hang)               # the port bound, nothing answered
    t0 = time.monotonic()
    with pytest.raises(AbortPDU):       # BACnet's "no response" after the client's timeout
        asyncio.run(read(theta))
    assert 0.4 <= time.monotonic() - t0 < 3.0
    bt.inject(Fault.none)               # serving again: the plant's values

    def served() -> float | None:
        try:
            return asyncio.run(read(theta))
        except ErrorRejectAbortNack:
            return None

    deadline = time.monotonic() + 5.0
    while served() in (None, 0.0) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert served() not in (None, 0.0)
