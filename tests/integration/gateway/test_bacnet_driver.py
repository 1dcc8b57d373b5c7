"""What only the BACnet/IP driver does, against bacpypes3 devices on loopback ports of the test:
ReadPropertyMultiple and the fall-back to single reads, write priorities and relinquish, COV
and a device restart, the object types, BACnet's errors (``BaseException``s in bacpypes3) kept
inside the driver, foreign-device registration with a BBMD and a device behind a router."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from typing import Any

import pytest
from gw_helpers import LoopThread, fast_mapping  # type: ignore[import-not-found]

from services.gateway.drivers.bacnet import BacnetDriver
from services.gateway.drivers.base import DeviceUnavailable, DriverError
from services.gateway.runtime import READ_KINDS
from services.orchestrator.stack.processes import free_ports
from services.twin.field.bacnet_server import BacnetPointServer
from shared.fieldmap.mapping import GatewayMapping, PointKind, Protocol, parse_mapping

TIMEOUT_S = 0.5


@pytest.fixture(scope="module")
def loop() -> Iterator[LoopThread]:
    lt = LoopThread()
    yield lt
    lt.close()


def _mapping(**bacnet: Any) -> GatewayMapping:
    m = fast_mapping(Protocol.bacnet_ip, timeout_s=TIMEOUT_S, scan_s=0.1)
    if not bacnet:
        return m
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    data["devices"][0]["bacnet"].update(bacnet)
    return parse_mapping(data)


def _readable(m: GatewayMapping) -> list:
    return [p for p in m.points if p.kind in READ_KINDS]


def _serve(loop: LoopThread, m: GatewayMapping, body: Any, **server: Any) -> None:
    srv = BacnetPointServer(m, m.devices[0].id, alive_period_s=None, **server)

    async def main() -> None:
        for i, p in enumerate(m.of_kind(PointKind.measurement)):
            await srv.set(p.id, 1.5 + i)
        await srv.start()
        drv = BacnetDriver(m.devices[0])
        try:
            await body(drv, srv)
        finally:
            await drv.close()
            await srv.stop()

    loop.run(main(), timeout_s=90)


async def _until(pred: Any, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return False


def test_rpm_when_offered_single_reads_otherwise_and_after_a_reject(loop) -> None:
    m = _mapping(cov=False)
    want = {p.id: 1.5 + i for i, p in enumerate(m.of_kind(PointKind.measurement))}

    async def with_rpm(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        await drv.connect()
        assert drv.read_multiple and not drv.cov
        n0 = drv.health().requests
        got = await drv.read_many(_readable(m))
        # 56 properties at 40 a request: two requests
        assert drv.health().requests - n0 == 2
        assert {pid: got[pid].value for pid in want} == pytest.approx(want)

    async def without(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        await drv.connect()
        assert not drv.read_multiple                  # not in its services supported
        n0 = drv.health().requests
        got = await drv.read_many(_readable(m))
        assert drv.health().requests - n0 == len(_readable(m))   # one ReadProperty each
        assert {pid: got[pid].value for pid in want} == pytest.approx(want)
        drv.read_multiple = True                      # as if it had said it takes RPM
        got = await drv.read_many(_readable(m))       # rejected: single reads from then on
        assert not drv.read_multiple and drv.health().extra["read_multiple"] == 0
        assert {pid: got[pid].value for pid in want} == pytest.approx(want)

    _serve(loop, m, with_rpm)
    _serve(loop, m, without, read_multiple=False)


def test_writes_at_the_points_priority_and_relinquish_hands_back(loop) -> None:
    m = fast_mapping(Protocol.bacnet_ip, timeout_s=TIMEOUT_S)
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    for p in data["points"]:
        if p["id"] == "p_bat_kw":
            p["priority"] = 12
    m = parse_mapping(data)

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        await drv.connect()
        heat, bat = m.point("q_heat_kw[hall_a]"), m.point("p_bat_kw")
        srv.bacnet.set_raw(heat.id, 20.0, 16)         # the site's program at 16
        await drv.write(heat, 80.0)                   # the point's priority: 8 by default
        await drv.write(bat, -30.0)                   # configured: 12
        await drv.write(heat, 90.0, priority=5)       # a caller's priority wins
        slots = srv.priority_array(heat.id)
        assert (slots[4], slots[7], slots[15]) == (90.0, 80.0, 20.0)
        assert srv.priority_array(bat.id)[11] == -30.0
        assert srv.get(heat.id) == 90.0
        await drv.release(heat, priority=5)
        assert srv.get(heat.id) == 80.0
        await drv.release(heat)                       # NULL at 8: the program at 16 again
        assert srv.priority_array(heat.id)[7] is None and srv.get(heat.id) == 20.0
        await drv.release(bat)
        assert srv.priority_array(bat.id)[11] is None
        assert srv.bacnet.writes_by_priority == {8: 1, 12: 1, 5: 1}
        assert srv.bacnet.relinquished_by_priority == {8: 1, 12: 1, 5: 1}
        with pytest.raises(DriverError, match="read-only"):   # an input object
            await drv.write(m.point("p_pv_kw"), 1.0)

    _serve(loop, m, body)


def test_cov_values_come_from_notifications_and_a_restart_is_noticed(loop) -> None:
    m = _mapping()
    pts = _readable(m)
    theta = m.point("theta_degc[hall_a]")

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        await drv.connect()
        assert drv.cov and drv.read_multiple
        await drv.read_many(pts)
        assert await _until(lambda: drv.health().extra.get("cov_pending") == 0)
        assert drv.health().extra["cov_subscriptions"] == len(pts) - 1   # all but alive
        assert not drv._cov_refused
        await srv.set(theta.id, 33.25)
        assert await _until(lambda: drv._cov_values.get((0, theta.address.instance)) == 33.25)
        n0 = drv.health().requests
        got = await drv.read_many(pts)
        assert got[theta.id].value == 33.25
        assert drv.health().requests - n0 == 1   # the alive counter and the restart time only
        # the device restarts between two reads: its subscribers are forgotten
        await srv.stop()
        await srv.start()
        await srv.set(theta.id, 12.5)               # no notification: nobody is subscribed
        got = await drv.read_many(pts)
        assert drv.restarts_seen == 1 and got[theta.id].value == 12.5
        assert await _until(lambda: drv.health().extra.get("cov_pending") == 0)
        await srv.set(theta.id, 13.5)               # subscribed again
        assert await _until(lambda: drv._cov_values.get((0, theta.address.instance)) == 13.5)
        assert (await drv.read_many(pts))[theta.id].value == 13.5

    _serve(loop, m, body)


def test_a_device_without_cov_is_polled(loop) -> None:
    m = _mapping()

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        await drv.connect()
        assert not drv.cov
        await srv.set("p_pv_kw", 7.25)
        assert (await drv.read_many(_readable(m)))["p_pv_kw"].value == 7.25

    _serve(loop, m, body, cov=False)


def test_object_types_and_errors_stay_inside_the_driver(loop) -> None:
    port, = free_ports(1)
    dev = {"id": "ahu", "protocol": "bacnet_ip", "host": "127.0.0.1", "port": port,
           "timeout_s": TIMEOUT_S, "retries": 0, "bacnet": {"device_instance": 77, "cov": False}}

    def pt(pid: str, kind: str, otype: str, inst: int, dtype: str, **kw: Any) -> dict:
        return {"id": pid, "device": "ahu", "kind": kind,
                "address": {"object_type": otype, "instance": inst, "type": dtype}, **kw}

    sp = {"limits": [0, 100], "fallback": "release"}
    m = parse_mapping({"devices": [dev], "points": [
        pt("fan_mode", "setpoint", "multi-state-value", 1, "uint16", limits=[1, 4],
           fallback="release"),
        pt("supply_sp", "setpoint", "analog-value", 2, "float32", **sp),
        pt("damper", "setpoint", "analog-output", 3, "int16", **sp),
        pt("run", "enable", "binary-value", 4, "bool"),
        pt("fan_cmd", "measurement", "binary-output", 5, "bool"),
        pt("filter_alarm", "measurement", "binary-input", 6, "bool"),
        pt("supply_t", "measurement", "analog-input", 7, "float32")]})
    ghost = parse_mapping({"devices": [dev], "points": [
        pt("ghost", "measurement", "analog-value", 99, "float32")]}).point("ghost")

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        await srv.set("filter_alarm", 1.0)
        await srv.set("supply_t", 18.5)
        await srv.set("fan_cmd", 1.0)
        await drv.connect()
        for pid, raw in (("fan_mode", 3.0), ("supply_sp", 21.5), ("damper", 40.0),
                         ("run", 1.0)):
            await drv.write(m.point(pid), raw)
        got = await drv.read_many(m.points)
        assert {pid: r.value for pid, r in got.items()} == {
            "fan_mode": 3.0, "supply_sp": 21.5, "damper": 40.0, "run": 1.0, "fan_cmd": 1.0,
            "filter_alarm": 1.0, "supply_t": 18.5}
        # an unknown object: its error, alone; alone in a request: the request's error
        got = await drv.read_many([ghost, m.point("supply_t")])
        assert got["ghost"].value is None and "unknown-object" in got["ghost"].error
        assert got["supply_t"].value == 18.5
        got = await drv.read_many([ghost])
        assert "unknown-object" in got["ghost"].error
        with pytest.raises(DriverError, match="unknown-object"):   # not a BaseException
            await drv.write(ghost, 1.0)
        with pytest.raises(DriverError, match="write-access-denied"):   # a measurement
            await drv.write(m.point("fan_cmd"), 0.0)
        assert drv.health().connected                # none of it broke the connection

    _serve(loop, m, body)


def test_a_wrong_device_instance_is_unavailable_with_a_hint(loop) -> None:
    m = _mapping(device_instance=4321)

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        with pytest.raises(DeviceUnavailable, match=r"bacnet\.device_instance"):
            await drv.connect()

    m_served = _mapping()      # the device is 1200
    srv_mapping = m_served.model_copy(update={"devices": [
        m_served.devices[0].model_copy(update={"port": m.devices[0].port})]})
    srv = BacnetPointServer(srv_mapping, srv_mapping.devices[0].id, alive_period_s=None)

    async def main() -> None:
        await srv.start()
        try:
            await body(BacnetDriver(m.devices[0]), srv)
        finally:
            await srv.stop()

    loop.run(main())


def test_foreign_device_registration_with_a_bbmd(loop) -> None:
    from bacpypes3.app import Application
    from bacpypes3.basetypes import BDTEntry, IPMode
    from bacpypes3.local.device import DeviceObject
    from bacpypes3.local.networkport import NetworkPortObject

    bbmd_port, = free_ports(1)
    m = _mapping(bbmd=f"127.0.0.1:{bbmd_port}", foreign_ttl_s=60)

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        port = NetworkPortObject(f"127.0.0.1:{bbmd_port}", objectIdentifier=("network-port", 1),
                                 objectName="NetworkPort-1", networkNumber=0,
                                 networkNumberQuality="unknown")
        port.bacnetIPMode = IPMode.bbmd
        port.bbmdAcceptFDRegistrations = True
        port.bbmdForeignDeviceTable = []
        port.bbmdBroadcastDistributionTable = [BDTEntry(f"127.0.0.1:{bbmd_port}")]
        bbmd = Application.from_object_list([DeviceObject(
            objectIdentifier=("device", 9), objectName="bbmd", vendorIdentifier=999), port])
        try:
            await drv.connect()
            assert await _until(lambda: drv.health().extra.get("bbmd_registration") == 0, 5.0)
            link = next(iter(bbmd.link_layers.values()))
            assert len(link.bbmdFDT) == 1 and link.bbmdFDT[0].fdTTL == 60
            assert (await drv.read_many([m.point("p_pv_kw")]))["p_pv_kw"].error is None
        finally:
            bbmd.close()

    _serve(loop, m, body)


def test_a_device_behind_a_router_is_reached_through_it(loop) -> None:
    """network 2 behind a BACnet router between two loopback ports; the route is configured,
    not asked for with a broadcast Who-Is-Router-To-Network."""
    from bacpypes3.app import Application
    from bacpypes3.local.device import DeviceObject
    from bacpypes3.local.networkport import NetworkPortObject

    port_1, port_2 = free_ports(2)
    m = _mapping()
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    data["devices"][0]["bacnet"].update(network=2, router=f"127.0.0.1:{port_1}",
                                        local_network=1)
    routed = parse_mapping(data)

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        def port(p: int, net: int) -> NetworkPortObject:
            return NetworkPortObject(f"127.0.0.1:{p}", objectIdentifier=("network-port", net),
                                     objectName=f"NetworkPort-{net}", networkNumber=net,
                                     networkNumberQuality="configured")

        router = Application.from_object_list([DeviceObject(
            objectIdentifier=("device", 5), objectName="router", vendorIdentifier=999),
            port(port_1, 1), port(port_2, 2)])
        via = BacnetDriver(routed.devices[0])
        try:
            await srv.set("p_pv_kw", 3.5)
            await via.connect()
            assert via.peer.addrNet == 2     # a remote station: network 2, the device's MAC
            assert via.peer.addrAddr == bytes([127, 0, 0, 1]) + m.devices[0].port.to_bytes(2, "big")
            assert (await via.read_many([routed.point("p_pv_kw")]))["p_pv_kw"].value == 3.5
            await via.write(routed.point("p_chp_kw"), 44.0)
            assert srv.get("p_chp_kw") == 44.0
            router.close()                  # without the router the device is out of reach
            with pytest.raises(DeviceUnavailable):
                await via.read_many([routed.point("p_pv_kw")])
        finally:
            await via.close()
            router.close()

    _serve(loop, m, body)


def test_a_whole_request_refused_for_one_object_isolates_it(loop) -> None:
    """Some devices answer an unknown object in a ReadPropertyMultiple with an error for the
    whole request (bacpypes3 answers per property): the driver reads that chunk property by
    property, marks only the unknown object, and reads it alone on the next polls."""
    m = _mapping(cov=False)
    ghost_map = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    ghost_map["points"].append({"id": "ghost", "device": m.devices[0].id, "kind": "measurement",
                                "address": {"object_type": "analog-value", "instance": 4000,
                                            "type": "float32"}})
    gm = parse_mapping(ghost_map)
    points = [p for p in gm.points if p.kind in READ_KINDS]      # the ghost is the last

    async def body(drv: BacnetDriver, srv: BacnetPointServer) -> None:
        from services.gateway.drivers.base import PointRefused

        await drv.connect()
        app = drv._app
        real = app.read_property_multiple
        asked: list[int] = []

        async def strict_rpm(peer: Any, spec: list[Any]) -> Any:   # refuses the whole request
            asked.append(len(spec) // 2)
            if any(getattr(x, "__len__", None) and len(x) == 2 and int(x[1]) == 4000
                   for x in spec[::2]):
                raise PointRefused("read properties: BACnet error object/unknown-object")
            return await real(peer, spec)

        ref = await drv.read_many(points[:-1])       # every point but the ghost
        want = {pid: r.value for pid, r in ref.items()}
        assert all(v is not None for v in want.values())
        app.read_property_multiple = strict_rpm
        got = await drv.read_many(points)
        assert got["ghost"].value is None and "unknown-object" in got["ghost"].error
        assert {pid: got[pid].value for pid in want} == pytest.approx(want)   # set-points too
        # the next poll: the ghost alone, the rest in requests that are answered
        asked.clear()
        n0 = drv.health().requests
        got = await drv.read_many(points)
        assert "unknown-object" in got["ghost"].error
        assert {pid: got[pid].value for pid in want} == pytest.approx(want)
        assert sum(asked) == len(points) - 1 and drv.health().requests - n0 == len(asked) + 1

    async def main() -> None:
        srv = BacnetPointServer(m, m.devices[0].id, alive_period_s=None)   # no object 4000
        for i, p in enumerate(m.of_kind(PointKind.measurement)):
            await srv.set(p.id, 1.5 + i)
        await srv.start()
        drv = BacnetDriver(gm.devices[0])
        try:
            await body(drv, srv)
        finally:
            await drv.close()
            await srv.stop()

    loop.run(main(), timeout_s=90)
