"""One contract for every field driver: the in-memory one, Modbus TCP against a pymodbus
server, OPC UA against an asyncua server and BACnet/IP against a bacpypes3 device, all on
loopback ports of the test."""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import pytest
from gw_helpers import LoopThread, fast_mapping  # type: ignore[import-not-found]

from services.gateway.drivers import make_driver
from services.gateway.drivers.base import DeviceUnavailable, Driver
from services.gateway.drivers.fake import FakeDriver, FakeField
from services.twin.field.fieldservers import FieldServer, field_server
from shared.fieldmap.mapping import (
    BacnetAddress,
    GatewayMapping,
    ModbusAddress,
    OpcuaAddress,
    Point,
    PointKind,
    Protocol,
    parse_mapping,
)

BACKENDS = ["fake", "modbus", "opcua", "bacnet"]
PROTOCOL_OF = {"fake": Protocol.modbus_tcp, "modbus": Protocol.modbus_tcp,
               "opcua": Protocol.opcua, "bacnet": Protocol.bacnet_ip}


class FakeServer:
    """The FieldServer interface over the in-memory device."""

    def __init__(self, mapping: GatewayMapping, device_id: str) -> None:
        self.points = {p.id: p for p in mapping.points_of(device_id)}
        self.field = FakeField(values={pid: 0.0 for pid in self.points})

    async def set(self, pid: str, value: float) -> None:
        self.field.values[pid] = self.points[pid].to_raw(value)

    def get(self, pid: str) -> float:
        return self.points[pid].to_eng(self.field.values[pid])

    async def start(self, *, zeros: bool = False) -> None:
        if zeros:
            self.field.values = {pid: 0.0 for pid in self.points}
        self.field.down = self.field.hung = False

    async def stop(self) -> None:
        self.field.down = True

    async def hang(self) -> None:
        self.field.hung = True


HUNG_BOUND_S = 30.0   # a call that ends within this did not hang


def _mapping(protocol: Protocol) -> GatewayMapping:
    m = fast_mapping(protocol, timeout_s=0.3)
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    for p in data["points"]:
        if p["id"] == "q_rad_kw" and protocol is not Protocol.bacnet_ip:   # BACnet relinquishes
            p.update(fallback="release", release_value=0.0)
    return parse_mapping(data)


@pytest.fixture(scope="module")
def loop() -> Iterator[LoopThread]:
    lt = LoopThread()
    yield lt
    lt.close()


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request: pytest.FixtureRequest, loop: LoopThread) -> Iterator[tuple[str, Any,
                                                                                  GatewayMapping]]:
    """One server per backend for the module (started once, restarted by the fault tests)."""
    name = request.param
    m = _mapping(PROTOCOL_OF[name])
    server: Any = FakeServer(m, m.devices[0].id) if name == "fake" else \
        field_server(m, m.devices[0].id, alive_period_s=None)
    loop.run(server.start())
    yield name, server, m
    if isinstance(server, FieldServer):
        loop.run(server.stop())


def _run(loop: LoopThread, backend: tuple[str, Any, GatewayMapping],
         body: Callable[[Driver, Any, GatewayMapping], Awaitable[None]]) -> None:
    name, server, m = backend
    dev = m.devices[0]

    async def main() -> None:
        await server.start()       # after a fault test: serving again
        driver: Driver = FakeDriver(dev, server.field) if name == "fake" else make_driver(dev)
        try:
            await driver.connect()
            await body(driver, server, m)
        finally:
            await driver.close()

    loop.run(main())


def _ghost(m: GatewayMapping) -> Point:
    dev = m.devices[0]
    addr: Any = {Protocol.modbus_tcp: {"table": "input", "register": 9000, "type": "float32"},
                 Protocol.opcua: {"node_id": "ns=2;s=no_such_node", "type": "float64"},
                 Protocol.bacnet_ip: {"object_type": "analog-input", "instance": 9000,
                                      "type": "float32"}}[dev.protocol]
    return Point.model_validate({"id": "ghost", "device": dev.id, "kind": "measurement",
                                 "address": addr})


def test_read_many_returns_every_point(loop: LoopThread, backend: Any) -> None:
    async def body(drv: Driver, srv: Any, m: GatewayMapping) -> None:
        values = {}
        for i, p in enumerate(m.points):
            v = 1.0 if p.kind in (PointKind.enable,) else \
                float(i) if p.kind in (PointKind.heartbeat, PointKind.alive_counter) else \
                round(1.3 + 0.11 * i, 2)
            if p.id.startswith("q_cool") or p.id in ("theta_air_degc", "p_dem_kw"):
                v = -v          # signed and sign-flipped encodings too
            if p.limits is not None:
                v = min(max(v, p.limits[0]), p.limits[1])
            values[p.id] = v
            await srv.set(p.id, v)
        got = await drv.read_many(m.points)
        assert set(got) == {p.id for p in m.points}
        for p in m.points:
            r = got[p.id]
            assert r.error is None, (p.id, r.error)
            assert p.to_eng(r.value) == pytest.approx(values[p.id], abs=abs(p.scale) / 2 + 1e-5)
        assert drv.health().connected and drv.health().last_ok_utc is not None
    _run(loop, backend, body)


def test_write_reaches_the_device_and_reads_back(loop: LoopThread, backend: Any) -> None:
    async def body(drv: Driver, srv: Any, m: GatewayMapping) -> None:
        cases = {"q_heat_kw[hall_a]": 123.25, "q_cool_kw[hall_b]": -42.3, "p_bat_kw": -12.5,
                 "p_chp_kw": 150.0, "enable": 1.0, "heartbeat": 65535.0}
        for pid, v in cases.items():
            p = m.point(pid)
            await drv.write(p, p.to_raw(v))
            assert srv.get(pid) == pytest.approx(v, abs=1e-4)
            back = (await drv.read_many([p]))[pid]
            assert p.to_eng(back.value) == pytest.approx(v, abs=1e-4)
        await drv.write(m.point("enable"), 0.0)
        assert srv.get("enable") == 0.0
    _run(loop, backend, body)


def test_release_writes_the_release_value(loop: LoopThread, backend: Any) -> None:
    """Modbus and OPC UA write the release value; BACnet relinquishes its priority and the
    device's own value (its relinquish default) is in force again."""
    async def body(drv: Driver, srv: Any, m: GatewayMapping) -> None:
        p = m.point("q_rad_kw")
        await srv.set("q_rad_kw", 12.0)       # the site's own value
        await drv.write(p, p.to_raw(400.0))
        assert srv.get("q_rad_kw") == 400.0
        await drv.release(p, priority=8)
        released = 12.0 if m.devices[0].protocol is Protocol.bacnet_ip else 0.0
        assert srv.get("q_rad_kw") == released
    _run(loop, backend, body)


def test_an_unknown_point_is_refused_alone(loop: LoopThread, backend: Any) -> None:
    async def body(drv: Driver, srv: Any, m: GatewayMapping) -> None:
        await srv.set("p_pv_kw", 77.0)
        got = await drv.read_many([_ghost(m), m.point("p_pv_kw")])
        assert got["ghost"].value is None and got["ghost"].error
        assert m.point("p_pv_kw").to_eng(got["p_pv_kw"].value) == pytest.approx(77.0)
    _run(loop, backend, body)


def test_a_stopped_device_is_unavailable(loop: LoopThread, backend: Any) -> None:
    async def body(drv: Driver, srv: Any, m: GatewayMapping) -> None:
        await srv.stop()
        t0 = time.monotonic()
        with pytest.raises(DeviceUnavailable):
            await drv.read_many(m.points)
        with pytest.raises(DeviceUnavailable):
            await drv.connect()
        # both gave up (at most after the call timeout); the bound only says neither hung,
        # a tighter one would measure the machine
        assert time.monotonic() - t0 < HUNG_BOUND_S
        assert not drv.health().connected and drv.health().failures >= 1
        await srv.start()
        await drv.connect()
        assert (await drv.read_many([m.point("p_pv_kw")]))["p_pv_kw"].error is None
    _run(loop, backend, body)


def test_a_hung_device_times_out(loop: LoopThread, backend: Any) -> None:
    async def body(drv: Driver, srv: Any, m: GatewayMapping) -> None:
        await srv.hang()
        t0 = time.monotonic()
        with pytest.raises(DeviceUnavailable) as exc:
            await drv.connect()
            await drv.read_many(m.points)
        took = time.monotonic() - t0
        # it waited for the device's timeout, and then gave up (the bound only says it did
        # not hang: a tighter one would measure the machine)
        assert m.devices[0].timeout_s * 0.9 <= took < HUNG_BOUND_S
        assert "no answer" in str(exc.value) or "timeout" in str(exc.value).lower() or \
            "No response" in str(exc.value)
        await srv.start()
        await drv.connect()
        assert (await drv.read_many([m.point("p_pv_kw")]))["p_pv_kw"].error is None
    _run(loop, backend, body)


def test_the_drivers_send_their_protocols_addresses() -> None:
    mb, ua, bn = (_mapping(p) for p in (Protocol.modbus_tcp, Protocol.opcua, Protocol.bacnet_ip))
    assert isinstance(mb.point("p_pv_kw").address, ModbusAddress)
    assert isinstance(ua.point("p_pv_kw").address, OpcuaAddress)
    assert isinstance(bn.point("p_pv_kw").address, BacnetAddress)
    from services.gateway.drivers.bacnet import BacnetDriver
    from shared.fieldmap.mapping import Device

    bacnet = Device(id="bms", protocol=Protocol.bacnet_ip, port=47808,
                    bacnet={"device_instance": 1234})
    assert isinstance(make_driver(bacnet), BacnetDriver)
