"""The virtual building over the wire: its register/node layout, its PLC, its faults.

Talks to it with plain protocol clients (pymodbus, asyncua) — not the gateway — so the field
side is checked on its own: values decode to what the plant simulates, written set-points
drive it, the watchdog hands over to the local thermostat, and each fault looks as specified.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Iterator
from datetime import UTC, datetime

import pytest

from services.orchestrator.stack.processes import free_ports
from services.twin.fake import fake_engine_factory
from services.twin.field.config import accelerated
from services.twin.field.plant import Mode, VirtualPlant
from services.twin.field.runner import BuildingThread, Fault, VirtualBuilding
from services.twin.synthetic import SyntheticBoundarySource
from shared.building import Building
from shared.clock import SiteClock
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import (
    GatewayMapping,
    ModbusAddress,
    ModbusTable,
    Point,
    PointKind,
    Protocol,
    decode_registers,
    encode_registers,
    register_count,
)

START = datetime(2023, 2, 1, tzinfo=UTC)
SPEED = 3600.0     # one step per 0.5 s
WAIT_S = 30.0      # generous bound on a wait for a condition (returns as soon as it holds)
MB_TIMEOUT_S = 2.0  # the test's Modbus client


def _make(building: Building, mapping: GatewayMapping, watchdog_s: float = 1.0):
    def make() -> VirtualBuilding:
        plant = VirtualPlant(building, fake_engine_factory, SyntheticBoundarySource(building, seed=5),
                             dataset="synthetic", year=2023, start_utc=START, engine_kind="fake")
        return VirtualBuilding(mapping, plant, SiteClock.accelerated(SPEED, START),
                               watchdog_s=watchdog_s, anchor_clock=True)
    return make


# --- Modbus TCP -----------------------------------------------------------------------------
class Mb:
    """A pymodbus client that reads and writes the mapping's points."""

    def __init__(self, mapping: GatewayMapping) -> None:
        from pymodbus.client import ModbusTcpClient

        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
        self.m, self.dev = mapping, mapping.devices[0]
        # a busy machine may take a while to answer a read: a generous client timeout
        self.c = ModbusTcpClient(self.dev.host, port=self.dev.port, timeout=MB_TIMEOUT_S,
                                 retries=0)
        self.c.connect()

    def read(self, pid: str) -> float:
        p = self.m.point(pid)
        a = p.address
        assert isinstance(a, ModbusAddress)
        u = self.dev.unit_id
        if a.table is ModbusTable.coil:
            return float(self.c.read_coils(a.reg, count=1, device_id=u).bits[0])
        n = register_count(a.type)
        fn = (self.c.read_input_registers if a.table is ModbusTable.input
              else self.c.read_holding_registers)
        regs = fn(a.reg, count=n, device_id=u).registers
        return p.to_eng(decode_registers(regs, a.type, self.dev.byte_order, self.dev.word_order))

    def write(self, pid: str, value: float) -> None:
        p: Point = self.m.point(pid)
        a = p.address
        assert isinstance(a, ModbusAddress)
        if a.table is ModbusTable.coil:
            self.c.write_coil(a.reg, bool(value), device_id=self.dev.unit_id)
            return
        regs = encode_registers(p.to_raw(value), a.type, self.dev.byte_order, self.dev.word_order)
        self.c.write_registers(a.reg, regs, device_id=self.dev.unit_id)

    def close(self) -> None:
        self.c.close()


@pytest.fixture
def modbus(building) -> Iterator[tuple[BuildingThread, GatewayMapping]]:
    port, = free_ports(1)
    mapping = accelerated(load_example(Protocol.modbus_tcp, building), port=port, speed=SPEED)
    with BuildingThread(_make(building, mapping)) as bt:
        yield bt, mapping


def _wait(pred, timeout_s: float = WAIT_S, every_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(every_s)
    return False


def test_modbus_layout_serves_the_plants_values(modbus, building):
    bt, mapping = modbus
    mb = Mb(mapping)
    plant = bt.building.plant
    values = plant.values()
    step = plant.step_index
    for p in mapping.of_kind(PointKind.measurement):
        if plant.step_index != step:   # a step boundary passed meanwhile: read again
            values, step = plant.values(), plant.step_index
        tol = abs(p.scale) / 2 + 1e-6 * max(1.0, abs(values[p.id]))
        assert mb.read(p.id) == pytest.approx(values[p.id], abs=tol), p.id
    a0 = mb.read("alive_counter")
    assert _wait(lambda: mb.read("alive_counter") != a0)
    mb.close()


def test_modbus_setpoints_drive_the_plant_while_enabled_and_the_heartbeat_lives(modbus, building):
    bt, mapping = modbus
    mb = Mb(mapping)
    names = building.zone_names
    zone = names[building.building_idx[0]]
    hb = [0]

    def beat(enable: bool = True) -> None:
        hb[0] += 1
        mb.write("heartbeat", hb[0])
        mb.write("enable", 1.0 if enable else 0.0)
        mb.write(f"q_heat_kw[{zone}]", 42.0)
        mb.write("p_chp_kw", 30.0)

    assert bt.state().mode is Mode.local          # nobody enabled it yet
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and bt.state().steps_ems < 2:
        beat()
        time.sleep(0.1)
    s = bt.state()
    assert s.mode is Mode.ems and s.steps_ems >= 2
    ems_steps = [e for e in bt.building.logs if e.mode is Mode.ems]
    assert ems_steps[-1].applied[f"q_heat_kw[{zone}]"] == pytest.approx(42.0, abs=1e-4)
    assert _wait(lambda: mb.read(f"delivered.q_heat_kw[{zone}]") == pytest.approx(42.0, abs=1e-3))
    assert mb.read("delivered.p_chp_kw") == pytest.approx(30.0, abs=1e-3)
    # the heartbeat stops: the watchdog (1 s) hands over to the local thermostat
    t0 = time.monotonic()
    assert _wait(lambda: bt.state().mode is Mode.local)
    assert time.monotonic() - t0 >= 0.9      # not before the watchdog's second (no upper bar:
    state = bt.state()                       # the PLC's own heartbeat age says why it went)
    assert "heartbeat stopped" in state.reason
    assert state.heartbeat_age_s is not None and state.heartbeat_age_s >= 1.0
    n_local = bt.state().steps_local
    assert _wait(lambda: bt.state().steps_local > n_local)
    local = bt.building.logs[-1]
    assert local.mode is Mode.local and local.applied["p_chp_kw"] == 0.0
    # enable cleared while the heartbeat goes on: local as well
    for _ in range(5):
        beat(enable=False)
        time.sleep(0.05)
    assert bt.state().mode is Mode.local and bt.state().reason == "enable point cleared"
    mb.close()


def test_modbus_faults(modbus, building):
    from pymodbus.exceptions import ModbusIOException

    bt, mapping = modbus
    mb = Mb(mapping)
    theta = f"theta_degc[{building.zone_names[0]}]"
    # freeze: the server answers, values and the alive counter stand still across steps
    bt.inject(Fault.freeze)
    a, t, k = mb.read("alive_counter"), mb.read(theta), bt.state().step
    assert _wait(lambda: bt.state().step >= k + 2)
    assert (mb.read("alive_counter"), mb.read(theta)) == (a, t)
    bt.inject(Fault.none)
    assert _wait(lambda: mb.read("alive_counter") != a)
    # hang: connections are accepted, requests never answered
    bt.inject(Fault.hang)
    mb.close()
    hung = Mb(mapping)
    assert hung.c.connected
    t0 = time.monotonic()
    with pytest.raises(ModbusIOException):
        hung.read(theta)
    assert time.monotonic() - t0 >= 0.8 * MB_TIMEOUT_S   # it waited for the timeout
    hung.close()
    # stop: connections are refused
    bt.inject(Fault.stop)
    refused = Mb(mapping)
    assert not refused.c.connected
    refused.close()
    # zeros: the server is back, every value 0, the alive counter stopped at 0, enable cleared
    bt.inject(Fault.zeros)
    z = Mb(mapping)
    assert all(z.read(p.id) == 0.0 for p in mapping.points if p.kind is not PointKind.setpoint
               or p.scale > 0)
    assert z.read("alive_counter") == 0.0 and bt.state().enable is False
    time.sleep(0.3)
    assert z.read("alive_counter") == 0.0
    # back to normal: the plant ran on meanwhile, its values are served again
    bt.inject(Fault.none)
    assert _wait(lambda: z.read(theta) != 0.0)
    assert bt.state().step > k + 2
    z.close()


def test_fault_api_answers_before_the_server_has_changed(modbus):
    """POST /fault answers as soon as the fault holds (``pending``); the field server's stop or
    restart goes on after, and GET /state reaches ``applied`` (it used to await the server's
    stop and restart in the request: 9–14 s over OPC UA)."""
    import httpx

    from services.twin.field.app import create_control_app

    bt, mapping = modbus
    app = create_control_app(bt.building)

    async def post(fault: str) -> dict:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://vb") as c:
            r = await c.post("/fault", json={"fault": fault})
            assert r.status_code == 200
            return r.json()

    async def get() -> dict:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://vb") as c:
            return (await c.get("/state")).json()

    for fault in ("stop", "zeros", "none"):
        answer = bt.call(post(fault))
        assert answer["fault"] == fault and answer["fault_state"] == "pending"
        assert _wait(lambda: bt.call(get())["fault_state"] == "applied")
        assert bt.call(get())["fault"] == fault
        if fault == "stop":
            refused = Mb(mapping)
            assert not refused.c.connected
            refused.close()
    # the same fault again changes nothing: applied at once
    assert bt.call(post("none"))["fault_state"] == "applied"

    async def bad() -> int:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://vb") as c:
            return (await c.post("/fault", json={"fault": "melt"})).status_code

    assert bt.call(bad()) == 422
    state = bt.call(get())
    assert (state["fault"], state["fault_state"]) == ("none", "applied")   # unchanged


# --- OPC UA --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_opcua_layout_setpoints_watchdog_and_faults(building):
    from asyncua import Client, ua

    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    port, = free_ports(1)
    mapping = accelerated(load_example(Protocol.opcua, building), port=port, speed=SPEED)
    url = mapping.devices[0].url
    zone = building.zone_names[building.building_idx[0]]

    async def session(bt: BuildingThread) -> None:
        async with Client(url, timeout=2) as c:
            assert await c.get_namespace_index("urn:resems:building") == 2
            plant = bt.building.plant
            k = plant.step_index
            want = plant.values()
            got = await c.get_node(f"ns=2;s=theta_degc[{zone}]").read_value()
            if plant.step_index == k:
                assert got == pytest.approx(want[f"theta_degc[{zone}]"])
            with pytest.raises(ua.UaStatusCodeError):    # measurements are read-only
                await c.get_node(f"ns=2;s=theta_degc[{zone}]").write_value(1.0)
            hb, en = c.get_node("ns=2;s=heartbeat"), c.get_node("ns=2;s=enable")
            q = c.get_node(f"ns=2;s=q_heat_kw[{zone}]")
            for i in range(12):
                await hb.write_value(ua.DataValue(ua.Variant(i + 1, ua.VariantType.UInt16)))
                await en.write_value(ua.DataValue(ua.Variant(True, ua.VariantType.Boolean)))
                await q.write_value(ua.DataValue(ua.Variant(55.0, ua.VariantType.Double)))
                await asyncio.sleep(0.1)
            assert bt.state().mode is Mode.ems
            assert await c.get_node(f"ns=2;s=delivered.q_heat_kw[{zone}]").read_value() == \
                pytest.approx(55.0)
            alive = c.get_node("ns=2;s=alive_counter")
            a0 = await alive.read_value()
            deadline = time.monotonic() + WAIT_S
            while await alive.read_value() == a0:    # counts every I/O scan (50 ms)
                assert time.monotonic() < deadline
                await asyncio.sleep(0.05)
            bt.inject(Fault.freeze)
            a1 = await alive.read_value()
            await asyncio.sleep(0.6)
            assert await alive.read_value() == a1

    with BuildingThread(_make(building, mapping)) as bt:
        asyncio.run(session(bt))
        assert _wait(lambda: bt.state().mode is Mode.local)   # no heartbeat any more
        bt.inject(Fault.zeros)

        async def zeros() -> None:
            async with Client(url, timeout=2) as c:
                assert await c.get_node(f"ns=2;s=theta_degc[{zone}]").read_value() == 0.0
                assert await c.get_node("ns=2;s=alive_counter").read_value() == 0

        asyncio.run(zeros())
        bt.inject(Fault.stop)

        async def refused() -> None:
            with pytest.raises((OSError, TimeoutError, asyncio.TimeoutError)):
                async with Client(url, timeout=1):
                    pass

        asyncio.run(refused())
