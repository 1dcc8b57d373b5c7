"""Gateway benchmark (issue #12 item 10) against loopback pymodbus / asyncua / bacpypes3 servers.

    python benchmarks/bench_gateway.py [--reads 200] [--writes 100] [--faults 5]

For each protocol, with the shipped example mapping (57 points on one device) moved to a free
loopback port and polled every ``--scan`` seconds:

* ``read_ms``: one ``read_many`` of every readable point (measurements, set-points, signals):
  median and p95 (BACnet: polled, ReadPropertyMultiple of every point, COV off;
  ``read_cov_ms`` the same call once the COV subscriptions stand — the alive counter and the
  device's restart time read, the rest from notifications);
* ``write_confirmed_ms``: one set-point written through the runtime until its read-back is
  confirmed: median and p95;
* ``detect_lost_s``: server killed → every measurement ``comm_fail`` (median, max);
* ``detect_hung_s``: server hung (accepts, never answers) → every measurement ``comm_fail``;
* ``first_good_after_restart_s``: server back (after ``--down`` s away) → every measurement
  good again, which needs one alive-counter increment after the reconnect;
* ``lease_to_fallback_s``: lease end → the fallback done on the server (the gateway's share
  of "EMS dies → the building falls back"): the enable point cleared (Modbus, OPC UA), the
  set-point's priority 8 relinquished (BACnet).

UDP has no connection: a killed BACnet device is noticed by its timeout, like a hung one.

Prints JSON. Times are wall-clock; the machine's load shows in the p95.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.gateway.drivers import make_driver
from services.gateway.runtime import READ_KINDS, FieldRuntime, MemoryAudit
from services.orchestrator.stack.processes import free_ports
from services.twin.field.fieldservers import FieldServer, field_server, with_port
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import (
    DEFAULT_BACNET_PRIORITY,
    GatewayMapping,
    PointKind,
    Protocol,
    parse_mapping,
)
from shared.schemas.gateway import Quality


def _mapping(protocol: Protocol, scan_s: float, timeout_s: float, lease_s: float,
             alive_stale_s: float) -> GatewayMapping:
    m = load_example(protocol)
    m = with_port(m, m.devices[0].id, free_ports(1)[0])
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    data["devices"][0].update(scan_period_s=scan_s, timeout_s=timeout_s, retries=0)
    for p in data["points"]:
        if p["kind"] == "alive_counter":
            p["stale_after_s"] = alive_stale_s
        if p["kind"] == "setpoint":
            p["lease_s"] = lease_s
    return parse_mapping(data)


def _ms(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1000.0
    return {"median": round(float(np.median(a)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "n": len(xs)}


def _s(xs: list[float]) -> dict[str, float]:
    return {"median": round(statistics.median(xs), 3), "max": round(max(xs), 3), "n": len(xs)}


async def _wait(pred: Callable[[], bool], timeout_s: float) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        await asyncio.sleep(0.002)
    raise TimeoutError(f"not within {timeout_s} s")


def _all(rt: FieldRuntime, m: GatewayMapping, q: Quality) -> Callable[[], bool]:
    ids = [p.id for p in m.of_kind(PointKind.measurement)]
    return lambda: all(rt.state(i).quality is q for i in ids)


async def _reset(server: FieldServer, m: GatewayMapping) -> None:
    for p in m.of_kind(PointKind.measurement):
        lo, hi = p.valid_range or (0.0, 1.0)
        await server.set(p.id, lo + 0.4 * (hi - lo))


async def bench_protocol(protocol: Protocol, args: argparse.Namespace) -> dict[str, Any]:
    m = _mapping(protocol, args.scan, args.timeout, args.lease, args.alive_stale)
    dev = m.devices[0]
    server = field_server(m, dev.id, alive_period_s=args.alive_period)
    await _reset(server, m)
    t0 = time.monotonic()
    await server.start()
    out: dict[str, Any] = {"server_start_s": round(time.monotonic() - t0, 3),
                           "points": len(m.points)}
    readable = [p for p in m.points if p.kind in READ_KINDS]

    async def reads(device: Any) -> list[float]:
        drv = make_driver(device)
        await drv.connect()
        if device.bacnet is not None and device.bacnet.cov:   # the steady state: subscribed
            await drv.read_many(readable)
            await _wait(lambda: drv.health().extra.get("cov_pending") == 0, 60.0)
        lat = []
        for _ in range(args.reads):
            t = time.perf_counter()
            got = await drv.read_many(readable)
            lat.append(time.perf_counter() - t)
            assert all(r.error is None for r in got.values())
        await drv.close()
        return lat

    if dev.bacnet is not None:
        polled = dev.model_copy(update={"bacnet": dev.bacnet.model_copy(update={"cov": False})})
        out["read_ms"] = _ms(await reads(polled)) | {"points_read": len(readable)}
        out["read_cov_ms"] = _ms(await reads(dev)) | {"points_read": len(readable)}
    else:
        out["read_ms"] = _ms(await reads(dev)) | {"points_read": len(readable)}

    rt = FieldRuntime(m, {dev.id: make_driver(dev)}, audit=MemoryAudit(), seed=1,
                      tick_s=0.01, backoff_base_s=args.scan)
    await rt.start()
    await _wait(_all(rt, m, Quality.good), 10.0)
    wl = []
    for i in range(args.writes):
        t = time.perf_counter()
        (r,) = await rt.write_setpoints({"p_chp_kw": float(10 + i % 100)})
        wl.append(time.perf_counter() - t)
        assert r.confirmed, r
    out["write_confirmed_ms"] = _ms(wl)

    lost, hung, back = [], [], []
    for _ in range(args.faults):
        await server.stop()
        lost.append(await _wait(_all(rt, m, Quality.comm_fail), 10.0))
        await asyncio.sleep(args.down)
        t = time.monotonic()
        await server.start()
        back.append(await _wait(_all(rt, m, Quality.good), 60.0) + (time.monotonic() - t) * 0)
        await server.hang()
        hung.append(await _wait(_all(rt, m, Quality.comm_fail), 10.0))
        await server.start()
        await _wait(_all(rt, m, Quality.good), 60.0)
    out["detect_lost_s"] = _s(lost)
    out["detect_hung_s"] = _s(hung)
    out["first_good_after_restart_s"] = _s(back) | {"down_s": args.down}

    fb = []
    pid = "q_heat_kw[hall_a]"
    bacnet = protocol is Protocol.bacnet_ip
    slot = DEFAULT_BACNET_PRIORITY - 1

    def fallen_back() -> bool:
        if bacnet:
            return server.priority_array(pid)[slot] is None   # type: ignore[attr-defined]
        return server.get("enable") == 0.0

    for _ in range(args.faults):
        await rt.write_setpoints({pid: 50.0})
        assert server.get("enable") == 1.0
        lease_end = rt.setpoints[pid].lease_until
        assert lease_end is not None
        await _wait(fallen_back, args.lease + 5.0)
        fb.append(time.monotonic() - lease_end)
    out["lease_to_fallback_s"] = _s(fb) | {"lease_s": args.lease,
                                           "fallback": str(m.point(pid).fallback)}
    await rt.stop(fall_back=False)
    await server.stop()
    return out


async def main(args: argparse.Namespace) -> dict[str, Any]:
    result: dict[str, Any] = {
        "config": {"scan_period_s": args.scan, "timeout_s": args.timeout, "retries": 0,
                   "alive_counter_period_s": args.alive_period,
                   "alive_stale_after_s": args.alive_stale, "reads": args.reads,
                   "writes": args.writes, "faults": args.faults,
                   "backoff": "base = scan period, ×2 per failure, cap 30 s, ×U[0.5, 1)"}}
    for protocol in (Protocol.modbus_tcp, Protocol.opcua, Protocol.bacnet_ip):
        result[protocol.value] = await bench_protocol(protocol, args)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reads", type=int, default=200)
    ap.add_argument("--writes", type=int, default=100)
    ap.add_argument("--faults", type=int, default=5)
    ap.add_argument("--scan", type=float, default=0.1, help="scan period [s]")
    ap.add_argument("--timeout", type=float, default=1.0, help="device timeout [s]")
    ap.add_argument("--alive-period", type=float, default=0.1,
                    help="the servers' alive counter period [s]")
    ap.add_argument("--alive-stale", type=float, default=1.0, help="alive stale_after_s [s]")
    ap.add_argument("--down", type=float, default=2.0, help="seconds a server stays down")
    ap.add_argument("--lease", type=float, default=1.5, help="set-point lease [s]")
    print(json.dumps(asyncio.run(main(ap.parse_args())), indent=2))
