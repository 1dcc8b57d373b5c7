"""The virtual building's secure OPC UA endpoint (issue 29, defect 8): Basic256Sha256 Sign and
SignAndEncrypt under a certificate made on the fly, the only endpoint offered; the gateway's
driver with the building's certificate pinned reads the plant's values good, with a wrong pin
it says so at once, and a client without message security gets nothing."""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path

import pytest

from services.gateway.drivers.base import DeviceUnavailable
from services.gateway.drivers.opcua import OpcuaDriver
from services.orchestrator.stack.processes import free_ports
from services.twin.fake import fake_engine_factory
from services.twin.field.config import accelerated
from services.twin.field.fieldservers import OpcuaServerSecurity, make_certificate
from services.twin.field.plant import VirtualPlant
from services.twin.field.runner import BuildingThread, VirtualBuilding
from services.twin.synthetic import SyntheticBoundarySource
from shared.building import Building
from shared.clock import SiteClock
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import (
    GatewayMapping,
    OpcuaSecurityMode,
    PointKind,
    Protocol,
    parse_mapping,
)

pytestmark = pytest.mark.slow

SPEED = 60.0    # a 30-min step every 30 s: the values read stand still meanwhile


def _secured(m: GatewayMapping, mode: str, client: tuple[Path, Path], pin: Path) -> GatewayMapping:
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    data["devices"][0].update(security_mode=mode, certificate=str(client[0]),
                              private_key=str(client[1]), server_certificate=str(pin),
                              timeout_s=5.0, retries=0)
    return parse_mapping(data)


@pytest.mark.parametrize("mode", ["sign", "sign_and_encrypt"])
def test_the_gateway_reads_the_secure_building_with_the_pinned_certificate(
        building: Building, tmp_path: Path, mode: str) -> None:
    logging.getLogger("asyncua").setLevel(logging.CRITICAL)
    pki = tmp_path / "pki"
    server_cert, server_key = asyncio.run(make_certificate(pki, "vbuilding"))
    other_cert, _ = asyncio.run(make_certificate(pki, "impostor"))
    client = asyncio.run(make_certificate(pki, "gateway", client=True))
    assert oct(server_key.stat().st_mode & 0o777) == "0o600"
    port, = free_ports(1)
    served = accelerated(load_example(Protocol.opcua, building), port=port, speed=SPEED)
    security = OpcuaServerSecurity(OpcuaSecurityMode(mode), server_cert, server_key)

    def make() -> VirtualBuilding:
        from datetime import UTC, datetime

        t0 = datetime(2023, 2, 1, tzinfo=UTC)
        plant = VirtualPlant(building, fake_engine_factory, SyntheticBoundarySource(building, seed=5),
                             dataset="synthetic", year=2023, start_utc=t0, engine_kind="fake")
        return VirtualBuilding(served, plant, SiteClock.accelerated(SPEED, t0),
                               anchor_clock=True, opcua_security=security)

    measurements = served.of_kind(PointKind.measurement)

    async def session(bt: BuildingThread) -> None:
        assert bt.building is not None
        plant = bt.building.plant
        pinned = _secured(served, mode, client, server_cert)
        drv = OpcuaDriver(pinned.devices[0])
        await drv.connect()
        try:
            for _ in range(3):     # the values of one step (a boundary may fall in between)
                k = plant.step_index
                got = await drv.read_many(measurements)
                want = plant.values()
                if plant.step_index == k:
                    break
            assert all(r.error is None and r.value is not None for r in got.values())
            for p in measurements:
                raw = got[p.id].value
                assert raw is not None and p.to_eng(raw) == pytest.approx(want[p.id], abs=1e-4), p.id
        finally:
            await drv.close()
        wrong = OpcuaDriver(_secured(served, mode, client, other_cert).devices[0])
        t0 = time.monotonic()
        with pytest.raises(DeviceUnavailable,
                           match="the server's certificate does not match the pinned one"):
            await wrong.connect()
        assert time.monotonic() - t0 < wrong.call_timeout_s    # said so, not a timeout
        await wrong.close()
        plain = OpcuaDriver(served.devices[0])     # no message security: no endpoint for it
        with pytest.raises(DeviceUnavailable):
            await plain.connect()
            await plain.read_many(measurements)
        await plain.close()

    with BuildingThread(make) as bt:
        asyncio.run(session(bt))


def test_a_secure_endpoint_needs_signing_and_existing_files(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="sign or sign_and_encrypt"):
        OpcuaServerSecurity(OpcuaSecurityMode.none, tmp_path / "c.der", tmp_path / "k.pem")
    with pytest.raises(ValueError, match="is not a file"):
        OpcuaServerSecurity(OpcuaSecurityMode.sign, tmp_path / "c.der", tmp_path / "k.pem")
