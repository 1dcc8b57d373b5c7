"""OPC UA values carry the time the device set them (issue 29, defect 6): the point server
(the virtual building's and the tests') stamps Source- and ServerTimestamp with its site clock,
variant types explicit; the gateway's driver takes the SourceTimestamp as the reading's time,
turned into wall time on an accelerated site clock."""

from __future__ import annotations

import asyncio
import logging
from datetime import UTC, datetime, timedelta

import pytest
from gw_helpers import fast_mapping  # type: ignore[import-not-found]

from services.gateway.drivers.opcua import OpcuaDriver
from services.twin.field.fieldservers import field_server
from shared.clock import SiteClock
from shared.fieldmap.mapping import OpcuaAddress, Protocol

pytestmark = pytest.mark.slow

SIM_EPOCH = datetime(2023, 1, 16, tzinfo=UTC)
SPEED = 3600.0


def _aware(t: datetime) -> datetime:
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


@pytest.mark.parametrize("accelerated", [True, False], ids=["site-clock", "real-time"])
def test_values_carry_the_site_clocks_time_and_the_driver_reads_it(accelerated: bool) -> None:
    from asyncua import Client, ua

    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    served = fast_mapping(Protocol.opcua)
    dev = served.devices[0]
    clock = SiteClock.accelerated(SPEED, SIM_EPOCH) if accelerated else SiteClock()
    point = served.point("p_dem_kw")
    assert isinstance(point.address, OpcuaAddress)
    node_id = point.address.node_id

    async def main() -> None:
        server = field_server(served, dev.id, alive_period_s=None, clock=clock)
        await server.start()
        try:
            sim0, wall0 = clock.now(), datetime.now(UTC)
            await server.set("p_dem_kw", 1.5)
            sim1, wall1 = clock.now(), datetime.now(UTC)
            async with Client(dev.url, timeout=5) as c:   # an independent client
                dv = await c.get_node(node_id).read_data_value()
            assert dv.Value is not None
            assert dv.Value.Value == 1.5 and dv.Value.VariantType is ua.VariantType.Double
            assert dv.SourceTimestamp is not None and dv.ServerTimestamp is not None
            source = _aware(dv.SourceTimestamp)
            assert sim0 <= source <= sim1 and _aware(dv.ServerTimestamp) == source
            if accelerated:   # the simulated day, not today
                assert source.year == SIM_EPOCH.year < datetime.now(UTC).year
            drv = OpcuaDriver(dev, clock=clock)
            await drv.connect()
            try:
                reading = (await drv.read_many([point]))["p_dem_kw"]
            finally:
                await drv.close()
            assert reading.value == 1.5 and reading.source_time is not None
            # the gateway keeps wall times: the site time of the value, back on the wall clock
            # (OPC UA's DateTime has 100 ns ticks: a microsecond either way)
            tick = timedelta(microseconds=1)
            assert wall0 - tick <= reading.source_time <= wall1 + tick
            assert abs(reading.source_time - clock.to_wall(source)) <= tick
        finally:
            await server.stop()

    asyncio.run(main())
