"""The gateway's trend sampler (issue 29 item 7) against the in-memory driver on an accelerated
site clock: one sample per read point per interval, at the multiples of the interval, with
the quality the runtime holds (a refused point's samples say comm_fail, with no value)."""

from __future__ import annotations

import asyncio
import datetime as dt
import itertools
from collections import Counter, defaultdict

import pytest

from services.gateway.drivers.fake import FakeDriver, FakeField
from services.gateway.runtime import FieldRuntime, MemoryAudit
from services.gateway.settings import GatewaySettings
from services.gateway.trends import TrendSampler
from shared.clock import SiteClock
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import GatewayMapping, PointKind, Protocol, parse_mapping
from shared.schemas.gateway import Quality
from shared.schemas.trends import TrendSample

DEV = "plant_modbus"
SIM_EPOCH = dt.datetime(2023, 3, 1, 6, 0, 7, tzinfo=dt.UTC)   # not on a minute boundary
INTERVAL_S = 60.0
SPEED = 300.0          # a site minute every 0.2 s of wall time


class CountingDriver(FakeDriver):
    """The in-memory device whose program counts its alive counter on every read."""

    async def read_many(self, points):
        self.field.values["alive_counter"] = self.field.values.get("alive_counter", 0.0) + 1
        return await super().read_many(points)


class Samples(list[TrendSample]):
    def record(self, sample: TrendSample) -> None:
        self.append(sample)


def _mapping() -> GatewayMapping:
    data = load_example(Protocol.modbus_tcp).model_dump(mode="json", by_alias=True,
                                                        exclude_none=True)
    data["devices"][0].update(scan_period_s=0.02, timeout_s=0.3, retries=0)
    for p in data["points"]:
        if p["kind"] == "alive_counter":
            p["stale_after_s"] = 0.6
    return parse_mapping(data)


def _field(m: GatewayMapping) -> FakeField:
    f = FakeField()
    for i, p in enumerate(m.points):
        f.values[p.id] = p.to_raw(20.0 + i / 8) if p.id.startswith("theta") else 0.0
    f.values["p_dem_kw"] = -250.0
    f.values["theta_degc[hall_b]"] = 9000          # 90 °C: outside the valid range
    return f


async def _sampled(intervals: int, refused: set[str]) -> tuple[Samples, TrendSampler,
                                                                FakeField, GatewayMapping]:
    m = _mapping()
    f = _field(m)
    f.refused |= refused
    rt = FieldRuntime(m, {DEV: CountingDriver(m.device(DEV), f)}, audit=MemoryAudit(),
                      tick_s=0.02)
    clock = SiteClock.accelerated(SPEED, SIM_EPOCH)
    sink = Samples()
    sampler = TrendSampler(rt, clock, INTERVAL_S, sink, "gw-test")
    await rt.start()
    try:
        sampler.start()
        deadline = asyncio.get_running_loop().time() + 30
        while sampler.intervals < intervals:
            assert asyncio.get_running_loop().time() < deadline
            await asyncio.sleep(0.02)
        await sampler.stop()
    finally:
        await rt.stop(fall_back=False)
    return sink, sampler, f, m


def test_one_sample_per_point_per_interval_with_the_quality_held() -> None:
    refused = {"p_pv_kw", "e_bat_kwh"}
    sink, sampler, f, m = asyncio.run(_sampled(8, refused))
    read = [p.id for p in m.points if p.kind is not PointKind.heartbeat]
    assert sorted(sampler.points) == sorted(read)
    assert not any(p.kind is PointKind.heartbeat for p in m.points if p.id in sampler.points)
    kinds = {m.point(p).kind for p in sampler.points}
    assert {PointKind.measurement, PointKind.setpoint, PointKind.alive_counter} <= kinds
    by_time: dict[dt.datetime, list[TrendSample]] = defaultdict(list)
    for s in sink:
        by_time[s.time_utc].append(s)
    times = sorted(by_time)
    assert len(times) == sampler.intervals >= 8
    # at the multiples of the interval on the site clock, none twice, each after the start
    assert all(t.second == 0 and t.microsecond == 0 for t in times)
    assert times[0] > SIM_EPOCH and times[0] - SIM_EPOCH <= dt.timedelta(seconds=INTERVAL_S)
    steps = Counter((b - a).total_seconds() for a, b in itertools.pairwise(times))
    assert set(steps) <= {INTERVAL_S, 2 * INTERVAL_S}          # a late wake-up skips a slot
    assert steps[INTERVAL_S] >= len(times) - 2 - sampler.skipped
    assert sampler.skipped == sum(n for d, n in steps.items() if d > INTERVAL_S)
    for t in times:
        assert Counter(s.point for s in by_time[t]) == Counter({p: 1 for p in read})
    # after the first good reads: the refused points comm_fail with no value, the others good
    # with the engineering value of the field's raw one
    last = {s.point: s for s in by_time[times[-1]]}
    for pid in refused:
        s = last[pid]
        assert (s.quality, s.value, s.read_utc) == (Quality.comm_fail, None, None)
    s = last["theta_degc[hall_b]"]                  # read, never good: no value either
    assert (s.quality, s.value, s.read_utc) == (Quality.out_of_range, None, None)
    for pid in ("theta_degc[hall_a]", "p_dem_kw", "p_bat_kw"):
        s = last[pid]
        assert s.quality is Quality.good
        assert s.value == pytest.approx(m.point(pid).to_eng(f.values[pid]))
        # read on the site clock at most a few polls before the instant (the loop wakes a
        # little after it: a few ms of wall time are seconds of site time at this speed)
        assert s.read_utc is not None
        assert times[-1] - dt.timedelta(seconds=INTERVAL_S) < s.read_utc
        assert s.read_utc < times[-1] + dt.timedelta(seconds=INTERVAL_S)
    assert all(s.quality is Quality.comm_fail for s in sink if s.point in refused)
    # the alive counter counts on: its samples rise from one interval to the next
    alive = [s.value for s in sink if s.point == "alive_counter" and s.value is not None]
    assert len(alive) >= len(times) - 1 and all(b > a for a, b in itertools.pairwise(alive))


def test_the_interval_setting() -> None:
    assert GatewaySettings().gateway_trend_interval_s == 60.0
    assert GatewaySettings(gateway_trend_interval_s=0).gateway_trend_interval_s == 0
    for bad in (0.5, -1, float("nan"), 86_401):
        with pytest.raises(ValueError):
            GatewaySettings(gateway_trend_interval_s=bad)
