"""The gateway runtime against the in-memory driver: quality, writes, leases, heartbeat, polling."""

from __future__ import annotations

import asyncio
import itertools
import math
from typing import Any

import pytest

from services.gateway.drivers.base import RawReading
from services.gateway.drivers.fake import FakeDriver, FakeField
from services.gateway.runtime import FieldRuntime, MemoryAudit
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import GatewayMapping, PointKind, Protocol, parse_mapping
from shared.schemas.gateway import Quality

DEV = "plant_modbus"


class CountingDriver(FakeDriver):
    """The in-memory device whose program counts its alive counter on every read."""

    async def read_many(self, points):
        self.field.values["alive_counter"] = self.field.values.get("alive_counter", 0.0) + 1
        return await super().read_many(points)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _mapping(**point_updates: dict[str, Any]) -> GatewayMapping:
    m = load_example(Protocol.modbus_tcp)
    data = m.model_dump(mode="json", by_alias=True, exclude_none=True)
    for p in data["points"]:
        p.update(point_updates.get(p["id"], {}))
    return parse_mapping(data)


def _field(m: GatewayMapping) -> FakeField:
    f = FakeField()
    for p in m.points:
        f.values[p.id] = p.to_raw(21.0) if p.id.startswith("theta") else 0.0
    return f


def _runtime(m: GatewayMapping | None = None, **kw: Any) -> tuple[FieldRuntime, FakeField, Clock]:
    m = m or _mapping()
    f = _field(m)
    clock = Clock()
    rt = FieldRuntime(m, {DEV: FakeDriver(m.device(DEV), f)}, monotonic=clock,
                      audit=MemoryAudit(), **kw)
    return rt, f, clock


async def _connect(rt: FieldRuntime) -> None:
    await rt.drivers[DEV].connect()
    st = rt.devices[DEV]
    st.connected, st.connected_mono = True, rt._mono()


async def _poll_once(rt: FieldRuntime) -> None:
    pts = rt._readable(DEV)
    rt.ingest(rt.mapping.device(DEV), await rt.drivers[DEV].read_many(pts))


async def _alive_counting(rt: FieldRuntime, f: FakeField, clock: Clock) -> None:
    await _connect(rt)
    await _poll_once(rt)
    f.values["alive_counter"] += 1
    clock.t += 0.5
    await _poll_once(rt)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def test_good_values_and_scaling() -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        f.values["theta_degc[hall_a]"] = 2137           # int16 × 0.01 °C
        f.values["q_cool_kw[hall_a]"] = 555             # uint16 × −0.1 kW
        await _alive_counting(rt, f, clock)
        s = rt.state("theta_degc[hall_a]")
        assert s.quality is Quality.good and s.value == pytest.approx(21.37)
        assert s.receive_time is not None and s.source_time == s.receive_time
        assert rt.state("q_cool_kw[hall_a]").value == pytest.approx(-55.5)
    run(main())


def test_bad_values_from_the_field() -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        await _alive_counting(rt, f, clock)
        f.values["theta_degc[hall_a]"] = 9000           # 90 °C: outside [-20, 60]
        f.values["p_pv_kw"] = math.nan                   # a float32 NaN from the device
        f.refused.add("e_bat_kwh")                       # illegal address
        clock.t += 0.5
        await _poll_once(rt)
        s = rt.state("theta_degc[hall_a]")
        assert s.quality is Quality.out_of_range and s.value == pytest.approx(21.0)
        assert "90 degC lies outside the valid range [-20, 60]" in s.detail
        s = rt.state("p_pv_kw")
        assert s.quality is Quality.out_of_range and s.value == 0.0 and "finite" in s.detail
        assert rt.state("e_bat_kwh").quality is Quality.comm_fail
        assert rt.state("theta_degc[hall_b]").quality is Quality.good
    run(main())


def test_stale_after_no_good_read() -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        await _alive_counting(rt, f, clock)
        assert rt.state("p_dem_kw").quality is Quality.good
        clock.t += 3.01                                   # 3 scan periods of 1 s
        s = rt.state("p_dem_kw")
        assert s.quality is Quality.stale and "no good read for more than 3 s" in s.detail
    run(main())


def test_frozen_values_with_a_stopped_alive_counter_are_stale() -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        await _alive_counting(rt, f, clock)
        for _ in range(10):                               # reads go on, the counter stands
            clock.t += 0.6
            await _poll_once(rt)
        s = rt.state("theta_degc[hall_a]")
        assert s.quality is Quality.stale
        assert "alive counter stopped at 1" in s.detail
        # the frozen counter itself is stale too (issue 29, defect 6), its value the last read
        s = rt.state("alive_counter")
        assert s.quality is Quality.stale and "stopped at 1" in s.detail and s.value == 1.0
        f.values["alive_counter"] = 2                     # counting again: good again
        await _poll_once(rt)
        assert rt.state("theta_degc[hall_a]").quality is Quality.good
        assert rt.state("alive_counter").quality is Quality.good
    run(main())


def test_never_read_points_are_null_and_stale_not_zero() -> None:
    """Issue 29, defect 6: right after start no 0.0 for a point never read, and no permanent
    comm_fail "not read yet" (the heartbeat is written, not read)."""
    async def main() -> None:
        rt, f, clock = _runtime()
        every = rt.values(kinds=tuple(PointKind))
        assert all(s.value is None and s.quality is Quality.stale and s.detail == "not read yet"
                   for s in every.values())
        f.refused.add("p_pv_kw")                          # never answers
        await _alive_counting(rt, f, clock)
        s = rt.state("p_pv_kw")
        assert s.value is None and s.quality is Quality.comm_fail
        assert rt.state("p_dem_kw").value == 0.0 and rt.state("p_dem_kw").quality is Quality.good
        # the heartbeat: good with the counter it wrote, stale after two heartbeat periods
        assert rt.state("heartbeat").quality is Quality.stale
        assert await rt.beat() == 1
        s = rt.state("heartbeat")
        assert s.quality is Quality.good and s.value == 1.0 and f.values["heartbeat"] == 1.0
        clock.t += 2 * rt.mapping.heartbeat_period_s + 0.01
        assert rt.state("heartbeat").quality is Quality.stale
        f.refused.add("heartbeat")                        # a write refused: comm_fail, named
        assert await rt.beat() == 0
        s = rt.state("heartbeat")
        assert s.quality is Quality.comm_fail and "heartbeat write" in s.detail
    run(main())


def test_restart_serving_zeros_is_not_good() -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        await _alive_counting(rt, f, clock)
        for k in f.values:                                # the device restarts, all zeros
            f.values[k] = 0.0
        await _connect(rt)                                # the poller reconnects
        rt.devices[DEV].alive_last = None
        rt.devices[DEV].alive_counted = False
        await _poll_once(rt)
        s = rt.state("theta_degc[hall_a]")
        assert s.quality is Quality.stale and "not counted yet" in s.detail
        for _ in range(10):
            clock.t += 0.6
            await _poll_once(rt)
        assert rt.state("theta_degc[hall_a]").quality is Quality.stale
        assert "has not counted since the connection" in rt.state("p_dem_kw").detail
    run(main())


def test_writes_are_clamped_read_back_and_audited() -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        await _alive_counting(rt, f, clock)
        res = await rt.write_setpoints({"q_heat_kw[hall_a]": 300.0, "q_cool_kw[hall_a]": -55.56,
                                        "p_bat_kw": -12.0})
        by = {r.point: r for r in res}
        assert by["q_heat_kw[hall_a]"].clamped and by["q_heat_kw[hall_a]"].written == 190.0
        assert by["q_heat_kw[hall_a]"].confirmed
        # 0.1 kW raw steps: −55.56 kW is written as 556 × −0.1 and read back within one step
        assert f.values["q_cool_kw[hall_a]"] == 556 and by["q_cool_kw[hall_a]"].confirmed
        assert f.values["p_bat_kw"] == -120 and by["p_bat_kw"].readback == pytest.approx(-12.0)
        assert f.values["enable"] == 1.0                 # enabled before the first write
        audit = rt.audit.entries
        assert [e.action for e in audit] == ["enable", "write", "write", "write"]
        assert audit[1].clamped and audit[1].requested == 300.0 and audit[1].written == 190.0
        with pytest.raises(KeyError):
            await rt.write_setpoints({"theta_degc[hall_a]": 1.0})
    run(main())


def test_unconfirmed_read_back() -> None:
    class Stubborn(FakeDriver):
        async def write(self, point, raw, priority=None):   # the device keeps its own value
            if point.id == "p_chp_kw":
                return
            await super().write(point, raw, priority)

    async def main() -> None:
        m = _mapping()
        f = _field(m)
        rt = FieldRuntime(m, {DEV: Stubborn(m.device(DEV), f)}, audit=MemoryAudit())
        await _connect(rt)
        (r,) = await rt.write_setpoints({"p_chp_kw": 100.0})
        assert not r.confirmed and r.readback == 0.0 and "read back 0.0 kW" in r.error
        assert rt.counters.confirmed_writes == 0 and rt.counters.writes == 1   # enable apart
    run(main())


def test_rate_limit_ramps_to_the_target() -> None:
    async def main() -> None:
        m = _mapping(**{"p_chp_kw": {"max_rate_per_s": 10.0}})
        rt, f, clock = _runtime(m, tick_s=1.0)            # a ramp step a second
        await _alive_counting(rt, f, clock)               # read back 0 kW: the ramp's start
        clock.t += 0.5
        (r,) = await rt.write_setpoints({"p_chp_kw": 100.0})
        # the last good read was 0.5 s ago: 5 kW of room
        assert r.rate_limited and r.written == pytest.approx(5.0) and r.target == 100.0
        written = []
        for _ in range(12):
            clock.t += 1.0
            await rt.tick()
            written.append(rt.setpoints["p_chp_kw"].written)
        assert written[:3] == pytest.approx([15.0, 25.0, 35.0])
        assert written[-1] == pytest.approx(100.0)
        assert all(b - a <= 10.0 + 1e-9 for a, b in zip([5.0, *written], written, strict=False))
        assert f.values["p_chp_kw"] == 1000               # uint16 × 0.1 kW
        assert {e.action for e in rt.audit.entries} >= {"ramp"}
    run(main())


def test_rate_limit_gives_no_credit_for_idle_time() -> None:
    """Issue 29 defect 3: with max_rate_per_s 2 on p_chp_kw, a write after 27 s idle jumped
    from 100 to 45.9 kW at once. Every change is bounded from the last value written: one
    tick (0.1 s) of room, then 2 kW/s."""
    async def main() -> None:
        m = _mapping(**{"p_chp_kw": {"max_rate_per_s": 2.0}})
        rt, f, clock = _runtime(m)                        # tick_s 0.1
        f.values["p_chp_kw"] = 1000                       # the plant runs at 100 kW
        await _alive_counting(rt, f, clock)
        (r,) = await rt.write_setpoints({"p_chp_kw": 100.0})
        assert r.written == pytest.approx(100.0) and not r.rate_limited
        clock.t += 27.0                                   # idle
        (r,) = await rt.write_setpoints({"p_chp_kw": 45.9})
        assert r.rate_limited and r.written == pytest.approx(99.8)   # 2 kW/s × 0.1 s
        trail = [(clock.t, r.written)]
        for dt in [0.1] * 20 + [5.0] + [0.1] * 5:         # a 5 s hold-up of the loop as well
            clock.t += dt
            await rt.tick()
            trail.append((clock.t, rt.setpoints["p_chp_kw"].written))
        for (t0, a), (t1, b) in itertools.pairwise(trail):
            assert abs(b - a) <= 2.0 * min(t1 - t0, 0.1) + 1e-9
        assert trail[-1][1] == pytest.approx(99.8 - 0.2 * 26)
        assert f.values["p_chp_kw"] == round(trail[-1][1] * 10)    # uint16 × 0.1 kW
    run(main())


@pytest.mark.parametrize("point,fallback,check", [
    ("p_bat_kw", "safe_value", lambda f: f.values["p_bat_kw"] == 0.0),
    ("q_heat_kw[hall_a]", "clear_enable", lambda f: f.values["enable"] == 0.0),
])
def test_lease_expiry_runs_the_fallback(point: str, fallback: str, check: Any) -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        await _alive_counting(rt, f, clock)
        await rt.write_setpoints({point: 10.0 if point == "p_bat_kw" else 100.0})
        assert f.values["enable"] == 1.0
        lease = rt.mapping.lease_s(rt.mapping.point(point))
        assert lease == 2700.0
        clock.t += lease - 1.0
        await rt.tick()
        assert rt.counters.fallbacks == 0
        clock.t += 1.0
        await rt.tick()
        assert rt.counters.fallbacks == 1 and check(f)
        assert rt.audit.entries[-1].action == f"fallback_{fallback}"
        await rt.tick()                                   # runs once
        assert rt.counters.fallbacks == 1
        await rt.write_setpoints({point: 1.0})            # a new write takes over again
        assert f.values["enable"] == 1.0
    run(main())


def test_release_fallback_writes_the_release_value() -> None:
    async def main() -> None:
        m = _mapping(**{"q_rad_kw": {"fallback": "release", "release_value": 0.0,
                                     "lease_s": 5.0}})
        rt, f, clock = _runtime(m)
        await _alive_counting(rt, f, clock)
        await rt.write_setpoints({"q_rad_kw": 300.0})
        clock.t += 5.0
        await rt.tick()
        assert f.released == ["q_rad_kw"] and f.values["q_rad_kw"] == 0.0
        assert rt.audit.entries[-1].action == "fallback_release"
    run(main())


def test_heartbeat_counts_and_wraps() -> None:
    async def main() -> None:
        rt, f, _ = _runtime()
        await _connect(rt)
        for _ in range(3):
            await rt.beat()
        assert f.values["heartbeat"] == 3.0
        rt.heartbeat_value = 65535
        await rt.beat()
        assert f.values["heartbeat"] == 0.0               # uint16 wraps
        assert rt.counters.heartbeats == 4
    run(main())


def test_backoff_is_seeded_randomised_and_capped() -> None:
    m = _mapping()
    dev = m.device(DEV)
    a = [FieldRuntime(m, {DEV: FakeDriver(dev)}, seed=7).backoff_s(n, dev) for n in range(8)]
    b = [FieldRuntime(m, {DEV: FakeDriver(dev)}, seed=7).backoff_s(n, dev) for n in range(8)]
    assert a == b
    for n, d in enumerate(a):                         # base 1 s (the scan period)
        assert 0.5 * min(30, 2**n) <= d < min(30, 2**n)
    rt = FieldRuntime(m, {DEV: FakeDriver(dev)}, seed=1)
    assert max(rt.backoff_s(n, dev) for n in range(100)) <= 30.0


def test_poller_marks_a_dead_device_and_reconnects() -> None:
    """Two devices: the dead one turns comm_fail, the other keeps being read; it comes back."""
    async def main() -> None:
        base = _mapping().model_dump(mode="json", by_alias=True, exclude_none=True)
        base["devices"][0]["scan_period_s"] = 0.05
        base["devices"][0]["timeout_s"] = 0.1
        second = dict(base["devices"][0], id="meter")
        base["devices"].append(second)
        base["points"].append({"id": "extra", "device": "meter", "kind": "measurement",
                               "address": {"table": "input", "register": 0, "type": "uint16"}})
        m = parse_mapping(base)
        f1, f2 = _field(m), FakeField(values={"extra": 5.0})
        rt = FieldRuntime(m, {DEV: CountingDriver(m.device(DEV), f1),
                              "meter": FakeDriver(m.device("meter"), f2)},
                          backoff_base_s=0.05, seed=3)
        await rt.start()
        await asyncio.sleep(0.3)
        assert rt.state("extra").quality is Quality.good
        f1.hung = True                                    # hangs: answers nothing
        await asyncio.sleep(0.6)
        assert rt.state("p_dem_kw").quality is Quality.comm_fail
        assert "no answer within" in rt.state("p_dem_kw").detail
        reads = rt.devices["meter"].reads
        await asyncio.sleep(0.3)
        assert rt.devices["meter"].reads >= reads + 3     # the other device is not blocked
        assert rt.state("extra").quality is Quality.good
        f1.hung, f1.down = False, True                    # refuses
        await asyncio.sleep(0.3)
        assert "refused" in rt.state("p_dem_kw").detail
        f1.down = False
        await asyncio.sleep(1.0)
        assert rt.devices[DEV].connected
        assert rt.state("theta_degc[hall_a]").value == pytest.approx(21.0)
        await rt.stop()
    run(main())


def test_ingest_ignores_nothing_it_cannot_parse() -> None:
    rt, _, _ = _runtime()
    rt.ingest(rt.mapping.device(DEV), {"p_dem_kw": RawReading(None, error="timeout")})
    assert rt.state("p_dem_kw").quality is Quality.comm_fail
    assert rt.values(kinds=(PointKind.setpoint,)).keys() == {
        p.id for p in rt.mapping.of_kind(PointKind.setpoint)}


def test_every_write_sets_enable_again() -> None:
    async def main() -> None:
        rt, f, clock = _runtime()
        await _alive_counting(rt, f, clock)
        await rt.write_setpoints({"p_bat_kw": 5.0})
        f.values["enable"] = 0.0                          # the PLC restarted and cleared it
        await rt.write_setpoints({"p_bat_kw": 6.0})
        assert f.values["enable"] == 1.0
        assert [e.action for e in rt.audit.entries].count("enable") == 1   # audited once
    run(main())


@pytest.mark.slow
def test_a_device_that_connects_but_never_answers_backs_off() -> None:
    """Connects succeed, reads time out: the reconnect delay still grows."""
    class Mute(FakeDriver):
        async def read_many(self, points):
            self.field.hung = True
            try:
                return await super().read_many(points)
            finally:
                self.field.hung = False

    async def main() -> None:
        base = _mapping().model_dump(mode="json", by_alias=True, exclude_none=True)
        base["devices"][0].update(scan_period_s=0.01, timeout_s=0.01)
        m = parse_mapping(base)
        rt = FieldRuntime(m, {DEV: Mute(m.device(DEV), _field(m))}, backoff_base_s=0.01,
                          seed=5)
        await rt.start()
        await asyncio.sleep(2.0)                      # each read waits ~0.27 s
        st = rt.devices[DEV]
        await rt.stop(fall_back=False)
        # without the fix the attempts would restart at 0 on every successful connect
        assert st.attempts >= 3
        assert st.next_retry_s is not None and st.next_retry_s >= 0.01 * 2 ** 2 * 0.5
    run(main())


def test_units_are_converted_on_read_and_inverted_on_write() -> None:
    async def main() -> None:
        m = _mapping(**{"p_chp_kw": {"unit": "W", "scale": 10.0},
                        "theta_degc[hall_a]": {"unit": "degF", "scale": 0.1}})
        rt, f, clock = _runtime(m)
        f.values["theta_degc[hall_a]"] = 700                 # 70.0 °F
        await _alive_counting(rt, f, clock)
        s = rt.state("theta_degc[hall_a]")
        assert s.quality is Quality.good and s.value == pytest.approx(38.0 * 5.0 / 9.0)
        (r,) = await rt.write_setpoints({"p_chp_kw": 45.9})
        assert f.values["p_chp_kw"] == 4590                   # 45 900 W in 10 W steps
        assert r.confirmed and r.readback == pytest.approx(45.9)
    run(main())
