"""Commissioning (issue 29 item 4): ``ems gateway commission site.yaml``.

Connects to every device of a mapping with the gateway's own drivers
(:func:`services.gateway.drivers.make_driver`), reads every mapped point live once and judges
it: reachable (the device answered and did not refuse the point), the raw and the scaled value,
its quality — ``good``; ``comm_fail`` (no answer), ``refused`` (the device refused the point),
``out_of_range`` (outside the point's ``valid_range``), ``implausible`` (outside what the
building can be: its ``plausible`` temperatures, the battery's capacity, the API's signs,
the plant's set-point bounds), ``frozen`` (an alive counter that does not count within its
staleness, at most 10 s) — and its unit.

``write_test``: each set-point is written its current value (or a given test value, within
its limits) at its own priority, the read-back confirmed within the point's tolerance; a test
value is then written back to the value before, and a BACnet point is relinquished at its
priority afterwards, so the device ends as it began (commissioning runs with the gateway
stopped: nothing else commands at the gateway's priority). Every write goes to an audit
callback as the gateway's own writes do.

BACnet devices are read without COV subscriptions (a single pass needs none).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from services.gateway.drivers import DeviceUnavailable, DriverError, make_driver
from services.gateway.runtime import AuditEntry
from shared.building import Building
from shared.fieldmap.mapping import GatewayMapping, Point, PointKind, Protocol

AuditFn = Callable[[AuditEntry], None]
READBACK_TRIES = 5      # reads of a written value until it reads back (a device may lag)
READBACK_PAUSE_S = 0.1
MAX_ALIVE_WAIT_S = 10.0   # longest wait for an alive counter to count
ALIVE_POLL_S = 0.1


def building_bounds(building: Building) -> dict[str, tuple[float, float]]:
    """What the building's points can be at all, by API point name (those it bounds)."""
    from shared.fieldmap.mapping import measurement_names, setpoint_bounds

    required, _delivered = measurement_names(building)
    inf = math.inf
    out: dict[str, tuple[float, float]] = {}
    for name in required:
        if name.startswith("theta_degc["):
            out[name] = tuple(building.plausible.theta_zone_degc)  # type: ignore[assignment]
        elif name.startswith("p_server_kw[") or name == "p_dem_kw":
            out[name] = (-inf, 0.0)      # consumption is negative (DESIGN §2.2)
    out["theta_air_degc"] = tuple(building.plausible.theta_air_degc)  # type: ignore[assignment]
    out["e_bat_kwh"] = (0.0, building.plant.e_bat_capacity_kwh)
    out["p_pv_kw"] = (0.0, inf)          # supply is positive
    out |= setpoint_bounds(building)
    return out


@dataclass
class WriteTest:
    requested: float
    readback: float | None = None
    confirmed: bool = False
    restored: bool | None = None     # None: nothing to restore
    error: str | None = None


@dataclass
class PointCheck:
    point: str
    device: str
    kind: str
    unit: str
    reachable: bool = False
    raw: float | None = None
    value: float | None = None
    quality: str = "comm_fail"
    valid_range: tuple[float, float] | None = None
    bounds: tuple[float, float] | None = None
    error: str | None = None
    write: WriteTest | None = None

    @property
    def ok(self) -> bool:
        return self.quality == "good" and (self.write is None or (
            self.write.confirmed and self.write.restored is not False))

    def as_json(self) -> dict[str, Any]:
        """The check as JSON data (a number that is not finite — an open bound, a value never
        read — is null)."""
        d = _finite(asdict(self))
        d["ok"] = self.ok
        return d


def _finite(data: Any) -> Any:
    if isinstance(data, float):
        return data if math.isfinite(data) else None
    if isinstance(data, dict):
        return {k: _finite(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [_finite(v) for v in data]
    return data


def _inside(value: float, rng: tuple[float, float]) -> bool:
    tol = 1e-9 * max(1.0, abs(value))
    return rng[0] - tol <= value <= rng[1] + tol


def judge(check: PointCheck, point: Point, raw: float | None, error: str | None) -> None:
    """Fill in the reading's value and quality."""
    if raw is None:   # the device answered and refused this point
        check.reachable, check.quality, check.error = True, "refused", error
        return
    check.reachable, check.raw = True, raw
    if not math.isfinite(raw):
        check.quality, check.error = "not_a_number", f"raw value {raw}"
        return
    check.value = point.to_eng(raw)
    if check.valid_range is not None and not _inside(check.value, check.valid_range):
        check.quality = "out_of_range"
        check.error = f"{check.value:g} outside valid_range {list(check.valid_range)}"
    elif check.bounds is not None and not _inside(check.value, check.bounds):
        check.quality = "implausible"
        check.error = f"{check.value:g} outside the building's bounds {list(check.bounds)}"
    else:
        check.quality = "good"


def _audit(audit: AuditFn | None, point: Point, action: str, requested: float,
           readback: float | None, confirmed: bool, error: str | None = None) -> None:
    if audit is None:
        return
    audit(AuditEntry(time_utc=datetime.now(UTC), device=point.device, point=point.id,
                     action=action, requested=requested, written=requested, readback=readback,
                     confirmed=confirmed, reason="ems gateway commission --write-test",
                     error=error))


async def _read_back(driver: Any, point: Point, want: float) -> float | None:
    value: float | None = None
    for i in range(READBACK_TRIES):
        got = (await driver.read_many([point]))[point.id]
        if got.value is not None:
            value = point.to_eng(got.value)
            if abs(value - want) <= point.tolerance(want):
                return value
        if i + 1 < READBACK_TRIES:
            await asyncio.sleep(READBACK_PAUSE_S)
    return value


async def _write_test(driver: Any, point: Point, check: PointCheck, value: float | None,
                      audit: AuditFn | None) -> WriteTest:
    before = check.value
    if before is None:
        return WriteTest(requested=math.nan, error="not read: nothing to write back")
    target = before if value is None else value
    test = WriteTest(requested=target)
    limits = point.limits
    if limits is not None and not _inside(target, limits):
        test.error = (f"{target:g} is outside the limits {list(limits)}: give a test value "
                      f"with --value {point.id}=V")
        return test
    bacnet = driver.device.protocol is Protocol.bacnet_ip
    try:
        await driver.write(point, point.to_raw(target))
        test.readback = await _read_back(driver, point, target)
        test.confirmed = test.readback is not None and \
            abs(test.readback - target) <= point.tolerance(target)
        if not test.confirmed:
            test.error = f"wrote {target:g}, read back {test.readback}"
        _audit(audit, point, "commission_write", target, test.readback, test.confirmed,
               test.error)
        if bacnet:   # hand the priority back: the point reads what it read before
            await driver.release(point)
            back = await _read_back(driver, point, before)
            test.restored = back is not None and abs(back - before) <= point.tolerance(before)
            _audit(audit, point, "commission_release", before, back, test.restored)
        elif target != before:
            await driver.write(point, point.to_raw(before))
            back = await _read_back(driver, point, before)
            test.restored = back is not None and abs(back - before) <= point.tolerance(before)
            _audit(audit, point, "commission_restore", before, back, test.restored)
        if test.restored is False and test.error is None:
            test.error = f"not back at {before:g} after the test"
    except DriverError as exc:
        test.error = str(exc)
        _audit(audit, point, "commission_write", target, test.readback, False, str(exc))
    return test


async def _alive(driver: Any, point: Point, check: PointCheck, within_s: float) -> None:
    """An alive counter must count: read it until it changes, at most ``within_s`` (its
    staleness); one that does not is ``frozen`` — the device's program has stopped."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + within_s
    while loop.time() < deadline:
        await asyncio.sleep(ALIVE_POLL_S)
        got = (await driver.read_many([point]))[point.id]
        if got.value is not None and got.value != check.raw:
            return
    check.quality = "frozen"
    check.error = f"the alive counter stayed at {check.raw:g} for {within_s:g} s"


async def commission(mapping: GatewayMapping, building: Building, *,
                     points: Sequence[str] | None = None, write_test: bool = False,
                     values: dict[str, float] | None = None, audit: AuditFn | None = None,
                     progress: Callable[[str], None] = lambda _: None) -> list[PointCheck]:
    """Read (and with ``write_test`` write) every mapped point once; one check per point."""
    values = values or {}
    wanted = set(points) if points else None
    bounds = building_bounds(building)
    checks: list[PointCheck] = []
    for device in mapping.devices:
        pts = [p for p in mapping.points_of(device.id) if wanted is None or p.id in wanted]
        if not pts:
            continue
        if device.bacnet is not None and device.bacnet.cov:
            device = device.model_copy(update={"bacnet": device.bacnet.model_copy(
                update={"cov": False})})
        mine = {p.id: PointCheck(point=p.id, device=device.id, kind=p.kind.value,
                                 unit=p.api_unit_text,
                                 valid_range=p.valid_range, bounds=bounds.get(p.id))
                for p in pts}
        checks += mine.values()
        driver = make_driver(device)
        progress(f"device {device.id!r} ({device.protocol.value} {device.host}:{device.port}): "
                 f"{len(pts)} point(s)")
        try:
            await driver.connect()
            readings = await driver.read_many(pts)
            for p in pts:
                r = readings.get(p.id)
                judge(mine[p.id], p, None if r is None else r.value,
                      "no reading" if r is None else r.error)
            for p in pts:
                if p.kind is PointKind.alive_counter and mine[p.id].quality == "good":
                    await _alive(driver, p, mine[p.id], min(mapping.stale_after_s(p),
                                                            MAX_ALIVE_WAIT_S))
            if write_test:
                for p in pts:
                    if p.kind is PointKind.setpoint:
                        mine[p.id].write = await _write_test(driver, p, mine[p.id],
                                                             values.get(p.id), audit)
        except DeviceUnavailable as exc:
            # the device went away: what was not read is comm_fail, what was not write-tested
            # (a set-point read before it went) fails its write test
            for c in mine.values():
                if c.quality == "comm_fail":
                    c.reachable, c.error = False, str(exc)
                elif write_test and c.kind == PointKind.setpoint.value and c.write is None:
                    c.write = WriteTest(requested=math.nan, error=str(exc))
        finally:
            await driver.close()
    return checks
