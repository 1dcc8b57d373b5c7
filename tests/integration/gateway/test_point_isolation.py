"""One bad address does not take a device down (issue 29, defect 1): a Modbus TCP server that
serves input registers 0–60 and a mapping with ``p_pv_kw`` at 62. Only that point is
``comm_fail`` with its own address; the others read good; the split block is remembered."""

from __future__ import annotations

import asyncio

from gw_helpers import fast_mapping  # type: ignore[import-not-found]

from services.gateway.drivers.modbus import SPLIT_RETRY_READS, ModbusTcpDriver
from services.gateway.runtime import FieldRuntime, MemoryAudit
from services.twin.field.fieldservers import field_server
from shared.fieldmap.mapping import GatewayMapping, PointKind, Protocol, parse_mapping
from shared.schemas.gateway import Quality


def _moved(m: GatewayMapping, point: str, register: int) -> GatewayMapping:
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    for p in data["points"]:
        if p["id"] == point:
            p["address"]["register"] = register
    return parse_mapping(data)


def test_a_bad_address_marks_only_its_point() -> None:
    served = fast_mapping(Protocol.modbus_tcp)
    dev = served.devices[0].id
    # the server's input table ends at register 60 (the last float32 at 58–59, one spare)
    gw = _moved(served, "p_pv_kw", 62)

    async def main() -> None:
        server = field_server(served, dev, alive_period_s=0.05)
        await server.start()
        try:
            for p in served.of_kind(PointKind.measurement):
                await server.set(p.id, 1.5)
            drv = ModbusTcpDriver(gw.device(dev))
            await drv.connect()
            rt = FieldRuntime(gw, {dev: drv}, audit=MemoryAudit())
            points = rt._readable(dev)
            readings = await drv.read_many(points)
            bad = readings["p_pv_kw"]
            assert bad.value is None and bad.error == "Modbus exception 2 reading input 62+2"
            good = [pid for pid, r in readings.items() if pid != "p_pv_kw"]
            assert len(good) == len(points) - 1
            assert all(readings[pid].error is None for pid in good)
            assert readings["p_dem_kw"].value == 1.5
            rt.devices[dev].connected, rt.devices[dev].connected_mono = True, rt._mono()
            rt.ingest(gw.device(dev), readings)
            s = rt.state("p_pv_kw")
            assert s.quality is Quality.comm_fail and "input 62+2" in s.detail
            assert rt.state("delivered.p_grid_kw").quality is not Quality.comm_fail
            # the split is remembered: the next poll asks no failing block request, the
            # bad point alone and the rest in blocks without it
            assert drv.alone_points == {"p_pv_kw": SPLIT_RETRY_READS} and not drv.split_blocks
            before = drv.health().requests
            again = await drv.read_many(points)
            # holding 0+27, coil 0, input 0+60 and p_pv_kw alone
            assert drv.health().requests - before == 4
            assert again["p_pv_kw"].error == bad.error and again["p_dem_kw"].value == 1.5
            assert sum(1 for r in again.values() if r.error) == 1
            # after SPLIT_RETRY_READS polls the point is tried in its block again (and split
            # again while it fails: one failing block request and the singles, once)
            for _ in range(SPLIT_RETRY_READS - 1):   # the split reads, the first one above
                await drv.read_many(points)
            before = drv.health().requests
            await drv.read_many(points)
            singles = sum(1 for p in points if p.address.table.value == "input")
            assert drv.health().requests - before == 2 + 1 + singles
            assert drv.alone_points == {"p_pv_kw": SPLIT_RETRY_READS}
            before = drv.health().requests
            await drv.read_many(points)
            assert drv.health().requests - before == 4
            await drv.close()
        finally:
            await server.stop()

    asyncio.run(main())


def test_an_unknown_opcua_node_among_many_marks_only_its_point() -> None:
    served = fast_mapping(Protocol.opcua)
    dev = served.devices[0].id
    data = served.model_dump(mode="json", by_alias=True, exclude_none=True)
    for p in data["points"]:
        if p["id"] == "p_pv_kw":
            p["address"]["node_id"] = "ns=2;s=resems.no_such_node"
    gw = parse_mapping(data)

    async def main() -> None:
        from services.gateway.drivers.opcua import OpcuaDriver

        server = field_server(served, dev, alive_period_s=0.05)
        await server.start()
        try:
            await server.set("p_dem_kw", 1.5)
            drv = OpcuaDriver(gw.device(dev))
            await drv.connect()
            points = [p for p in gw.points if p.kind is not PointKind.heartbeat]
            readings = await drv.read_many(points)
            assert readings["p_pv_kw"].value is None
            assert "BadNodeIdUnknown" in (readings["p_pv_kw"].error or "")
            assert all(r.error is None for pid, r in readings.items() if pid != "p_pv_kw")
            assert readings["p_dem_kw"].value == 1.5
            await drv.close()
        finally:
            await server.stop()

    asyncio.run(main())
