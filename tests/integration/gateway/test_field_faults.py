"""Fault tests: the runtime over real Modbus TCP, OPC UA and BACnet/IP servers on loopback.

Killed server → comm_fail (how fast: ``benchmarks/bench_gateway.py``, detect_lost_s); hung
server → comm_fail after the timeout; a server
restarted serving zeros (its alive counter standing) is never taken as good; frozen values with
a stopped alive counter turn stale; writes over the wire are clamped and read back.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from gw_helpers import LoopThread, fast_mapping  # type: ignore[import-not-found]

from services.gateway.drivers import make_driver
from services.gateway.runtime import FieldRuntime, MemoryAudit
from services.twin.field.fieldservers import FieldServer, field_server
from shared.fieldmap.mapping import GatewayMapping, PointKind, Protocol
from shared.schemas.gateway import Quality

TIMEOUT_S = 0.3
ALIVE_STALE_S = 0.6
WAIT_S = 20.0   # generous bound on a wait for a condition (returns as soon as it holds)


@pytest.fixture(scope="module")
def loop() -> Iterator[LoopThread]:
    lt = LoopThread()
    yield lt
    lt.close()


PROTOCOLS = {"modbus": Protocol.modbus_tcp, "opcua": Protocol.opcua,
             "bacnet": Protocol.bacnet_ip}
# BACnet's reads cost tens of milliseconds of CPU here (bacpypes3 is pure Python, server and
# client share this process): polled every 0.2 s, a point is stale after 0.6 s without a read
SCAN_S = {Protocol.bacnet_ip: 0.2}


@pytest.fixture(scope="module", params=list(PROTOCOLS))
def site(request: pytest.FixtureRequest, loop: LoopThread) -> Iterator[tuple[FieldServer,
                                                                              GatewayMapping]]:
    protocol = PROTOCOLS[request.param]
    m = fast_mapping(protocol, timeout_s=TIMEOUT_S, alive_stale_s=ALIVE_STALE_S,
                     scan_s=SCAN_S.get(protocol, 0.05))
    server = field_server(m, m.devices[0].id, alive_period_s=0.05)
    loop.run(server.start())
    yield server, m
    loop.run(server.stop())


async def _reset(server: FieldServer, m: GatewayMapping) -> None:
    await server.start()
    server.freeze(False)
    for p in m.points:
        if p.kind is PointKind.measurement:
            lo, hi = p.valid_range or (0.0, 1.0)
            await server.set(p.id, round(lo + 0.37 * (hi - lo), 1))
    await server.set("theta_degc[hall_a]", 21.5)


async def _wait(pred: Callable[[], bool], timeout_s: float) -> float | None:
    """Seconds until ``pred()`` holds (polled every 10 ms), None if it never did."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        await asyncio.sleep(0.01)
    return None


def _measurements(m: GatewayMapping) -> list[str]:
    return [p.id for p in m.of_kind(PointKind.measurement)]


def _all(rt: FieldRuntime, m: GatewayMapping, q: Quality) -> Callable[[], bool]:
    ids = _measurements(m)
    return lambda: all(rt.state(i).quality is q for i in ids)


def _scenario(loop: LoopThread, site: tuple[FieldServer, GatewayMapping],
              body: Callable[[FieldRuntime, FieldServer, GatewayMapping], Any]) -> None:
    server, m = site

    async def main() -> None:
        await _reset(server, m)
        rt = FieldRuntime(m, {d.id: make_driver(d) for d in m.devices}, audit=MemoryAudit(),
                          backoff_base_s=0.05, backoff_cap_s=0.5, seed=11, tick_s=0.02)
        await rt.start()
        try:
            assert await _wait(_all(rt, m, Quality.good), WAIT_S) is not None, \
                {i: rt.state(i) for i in _measurements(m) if
                 rt.state(i).quality is not Quality.good}
            await body(rt, server, m)
        finally:
            await rt.stop(fall_back=False)
            await _reset(server, m)

    loop.run(main(), timeout_s=6 * WAIT_S)


def test_killed_server_turns_comm_fail_and_recovers(loop, site) -> None:
    async def body(rt: FieldRuntime, server: FieldServer, m: GatewayMapping) -> None:
        await server.stop()
        took = await _wait(_all(rt, m, Quality.comm_fail), WAIT_S)
        assert took is not None
        assert rt.state("theta_degc[hall_a]").value == pytest.approx(21.5)   # last good kept
        assert not rt.devices[m.devices[0].id].connected
        await server.start()
        assert await _wait(_all(rt, m, Quality.good), WAIT_S) is not None
    _scenario(loop, site, body)


def test_hung_server_turns_comm_fail_after_the_timeout(loop, site) -> None:
    async def body(rt: FieldRuntime, server: FieldServer, m: GatewayMapping) -> None:
        await server.hang()
        took = await _wait(_all(rt, m, Quality.comm_fail), WAIT_S)
        assert took is not None
        # the connection stays open and unanswered: it shows after the timeout, not sooner
        assert took >= TIMEOUT_S * 0.8
        detail = rt.state("p_dem_kw").detail or ""
        assert detail
        await asyncio.sleep(1.0)          # reconnects hit the hung port: still comm_fail
        assert _all(rt, m, Quality.comm_fail)()
        assert "no answer within" in (rt.state("p_dem_kw").detail or "")
    _scenario(loop, site, body)


def test_restart_serving_zeros_is_never_good(loop, site) -> None:
    async def body(rt: FieldRuntime, server: FieldServer, m: GatewayMapping) -> None:
        await server.stop()
        assert await _wait(_all(rt, m, Quality.comm_fail), WAIT_S) is not None
        await server.start(zeros=True)          # all zeros, alive counter standing
        dev = m.devices[0].id
        assert await _wait(lambda: rt.devices[dev].connected, WAIT_S) is not None
        seen_good = False
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            seen_good |= rt.state("theta_degc[hall_a]").quality is Quality.good
            await asyncio.sleep(0.01)
        assert not seen_good
        s = rt.state("theta_degc[hall_a]")
        assert s.quality is Quality.stale and "alive counter" in (s.detail or "")
        assert s.value == pytest.approx(21.5)  # the zeros are not taken
        server.freeze(False)                    # its program runs again: counting
        assert await _wait(lambda: rt.state("theta_degc[hall_a]").quality is Quality.good,
                           WAIT_S) is not None
        assert rt.state("theta_degc[hall_a]").value == 0.0
    _scenario(loop, site, body)


def test_frozen_values_with_a_stopped_alive_counter_turn_stale(loop, site) -> None:
    async def body(rt: FieldRuntime, server: FieldServer, m: GatewayMapping) -> None:
        server.freeze()
        took = await _wait(_all(rt, m, Quality.stale), WAIT_S)
        assert took is not None and took >= ALIVE_STALE_S - 0.1
        assert "stopped" in (rt.state("p_pv_kw").detail or "")
        s = rt.state("alive_counter")          # the frozen counter itself (issue 29)
        assert s.quality is Quality.stale and "stopped" in (s.detail or "")
        server.freeze(False)
        assert await _wait(_all(rt, m, Quality.good), WAIT_S) is not None
    _scenario(loop, site, body)


def test_bad_values_from_the_field_over_the_wire(loop, site) -> None:
    async def body(rt: FieldRuntime, server: FieldServer, m: GatewayMapping) -> None:
        await server.set("theta_degc[hall_b]", 95.0)            # outside [-20, 60]
        await server.set_raw("p_pv_kw", float("nan"))
        assert await _wait(lambda: rt.state("p_pv_kw").quality is Quality.out_of_range,
                           WAIT_S) is not None
        assert rt.state("theta_degc[hall_b]").quality is Quality.out_of_range
        assert rt.state("theta_degc[hall_a]").quality is Quality.good
    _scenario(loop, site, body)


def test_writes_over_the_wire_are_clamped_and_confirmed(loop, site) -> None:
    async def body(rt: FieldRuntime, server: FieldServer, m: GatewayMapping) -> None:
        res = {r.point: r for r in await rt.write_setpoints(
            {"q_heat_kw[hall_a]": 300.0, "q_cool_kw[canteen]": -76.0, "p_bat_kw": -12.3})}
        # building 1.2.0: hall_a heats up to 190 kW, the canteen cools up to 75 kW
        assert res["q_heat_kw[hall_a]"].clamped and server.get("q_heat_kw[hall_a]") == 190.0
        assert res["q_cool_kw[canteen]"].written == -75.0
        assert server.get("q_cool_kw[canteen]") == pytest.approx(-75.0)
        assert server.get("p_bat_kw") == pytest.approx(-12.3)
        assert all(r.confirmed for r in res.values())
        assert server.get("enable") == 1.0
        before = rt.heartbeat_value
        assert await rt.beat() == 1
        assert server.get("heartbeat") == before + 1
    _scenario(loop, site, body)
