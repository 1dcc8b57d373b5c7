"""What a real site needs at run time (issue #12 item 3): pollers, the value cache, safe writes.

:class:`FieldRuntime` runs in one asyncio loop:

* **A poller per device** reads all of its points every ``scan_period_s``. A device that does
  not answer marks its points ``comm_fail`` and is reconnected with a randomised exponential
  backoff (``base · 2^n`` capped at 30 s, times a factor in [0.5, 1) from a seeded RNG). Each
  device has its own task and every driver call is bounded by the device's timeout, so a dead
  or hung device never blocks the others.
* **The value cache** keeps per point the last good engineering value, source time, receive
  time and the quality of the last read. The quality reported (:meth:`FieldRuntime.values`) is
  evaluated at the time asked: ``comm_fail`` (the last read failed), ``out_of_range`` (outside
  the point's ``valid_range``, or not a finite number), ``stale`` (no good read within
  ``stale_after_s``, or the device's alive counter has stopped — or has not counted once since
  the gateway connected, which is how a device restarted without its program is caught), else
  ``good``. A value that is not good keeps the last good value; a point never read good has
  none (``None``) and is ``stale`` "not read yet" until its first read — never a 0.0 that
  looks like a measurement. The alive counter itself is ``stale`` while it stands (a frozen
  program's counter is as untrustworthy as its values). A heartbeat point, which is written
  and not read, carries the last counter written: ``good`` while the writes succeed (stale
  after ``stale_after_s``, default two heartbeat periods), ``comm_fail`` when one fails.
* **Set-point writes** (:meth:`FieldRuntime.write_setpoints`): the value is clamped to the
  point's limits, limited to ``max_rate_per_s`` (the rest follows as a ramp, one step per
  tick; a step moves at most ``max_rate_per_s × tick_s`` from the last value written,
  however long the point was idle or the loop was held up — no credit builds up), written, read back and confirmed within the point's tolerance. The device's enable
  point is set before the first write. Each write renews the point's **lease**
  (``lease_s``, default 1.5 control cycles); when a lease ends its **fallback** runs:
  ``safe_value`` writes the safe value, ``release`` hands the point back (BACnet relinquish;
  the ``release_value`` elsewhere), ``clear_enable`` clears the enable point so the site's local
  control takes over. Every write, ramp step, enable change and fallback goes to the
  :class:`AuditSink` (the datastore's audit trail).
* **The heartbeat**: every ``heartbeat_period_s`` the counter (modulo its type's range) is
  written to every heartbeat point — the site's watchdog hands over when it stops.

Durations are wall-clock seconds (``time.monotonic``); timestamps are UTC.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Protocol

from services.gateway.drivers.base import DeviceUnavailable, Driver, DriverError, RawReading
from shared.fieldmap.mapping import (
    Device,
    Fallback,
    GatewayMapping,
    Point,
    PointKind,
    raw_range,
)
from shared.fieldmap.mapping import Protocol as FieldProtocol
from shared.schemas.gateway import Quality

log = logging.getLogger("resems.gateway")

BACKOFF_CAP_S = 30.0
READ_KINDS = (PointKind.measurement, PointKind.alive_counter, PointKind.setpoint,
              PointKind.enable)


# --- the cache -----------------------------------------------------------------------------------
@dataclass
class CachedValue:
    """The cache entry of one point."""

    value: float | None = None           # the last good engineering value (None: none yet)
    raw: float | None = None             # the last raw value read (good or not)
    read_quality: Quality = Quality.stale
    detail: str | None = "not read yet"
    source_time: datetime | None = None
    receive_time: datetime | None = None
    good_mono: float | None = None       # monotonic time of the last good read


@dataclass(frozen=True)
class PointState:
    """A point's value and quality as reported at one moment."""

    value: float | None                  # None: never read good
    quality: Quality
    source_time: datetime | None
    receive_time: datetime | None
    detail: str | None = None


@dataclass
class DeviceState:
    connected: bool = False
    connected_mono: float | None = None
    attempts: int = 0                    # failed connects since the last success
    next_retry_s: float | None = None    # the backoff delay in force [s]
    last_error: str | None = None
    lost_mono: float | None = None       # when the device was last marked down
    reads: int = 0
    alive_last: float | None = None
    alive_changed_mono: float | None = None
    alive_counted: bool = False          # the counter moved since the connection


# --- audit ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AuditEntry:
    """One write or release the gateway made (or tried)."""

    time_utc: datetime
    device: str
    point: str
    action: str            # write | ramp | enable | fallback_safe_value | fallback_release | ...
    requested: float | None = None
    written: float | None = None
    readback: float | None = None
    confirmed: bool | None = None
    clamped: bool = False
    rate_limited: bool = False
    reason: str = ""
    error: str | None = None


class AuditSink(Protocol):
    def record(self, entry: AuditEntry) -> None:
        """Take one entry; never blocks the control loop and never raises."""


class MemoryAudit:
    """The last ``maxlen`` audit entries in memory (also what ``GET /audit`` shows)."""

    def __init__(self, maxlen: int = 10_000) -> None:
        self.entries: deque[AuditEntry] = deque(maxlen=maxlen)
        self.count = 0

    def record(self, entry: AuditEntry) -> None:
        self.entries.append(entry)
        self.count += 1


class FanoutAudit:
    def __init__(self, sinks: Sequence[AuditSink]) -> None:
        self.sinks = list(sinks)

    def record(self, entry: AuditEntry) -> None:
        for s in self.sinks:
            try:
                s.record(entry)
            except Exception:   # an audit sink must never stop a write
                log.exception("audit sink %r failed", s)


# --- set-points ------------------------------------------------------------------------------------
@dataclass
class SetpointState:
    target: float | None = None          # the clamped value asked for [unit]
    written: float | None = None         # the last value written [unit]
    written_mono: float | None = None
    confirmed: bool = False
    lease_until: float | None = None     # monotonic
    fallback_done: bool = True           # nothing to fall back from before the first write
    fallback_retry_mono: float = 0.0
    requested: float | None = None
    reason: str = ""


@dataclass(frozen=True)
class WriteResult:
    """What became of one requested set-point value."""

    point: str
    requested: float
    target: float                 # after clamping
    written: float | None         # what was written now (a ramp step when rate-limited)
    readback: float | None
    confirmed: bool
    clamped: bool
    rate_limited: bool
    error: str | None = None


@dataclass
class RuntimeCounters:
    writes: int = 0
    confirmed_writes: int = 0
    failed_writes: int = 0
    fallbacks: int = 0
    heartbeats: int = 0
    heartbeat_failures: int = 0
    extra: dict[str, int] = field(default_factory=dict)


def _utcnow() -> datetime:
    return datetime.now(UTC)


class FieldRuntime:
    """Pollers, cache, set-point writer, leases and heartbeat for one mapping (module docs)."""

    def __init__(self, mapping: GatewayMapping, drivers: dict[str, Driver], *,
                 audit: AuditSink | None = None, seed: int = 0, tick_s: float = 0.1,
                 backoff_base_s: float | None = None, backoff_cap_s: float = BACKOFF_CAP_S,
                 fallback_retry_s: float = 5.0,
                 monotonic: Callable[[], float] = time.monotonic,
                 utcnow: Callable[[], datetime] = _utcnow) -> None:
        missing = [d.id for d in mapping.devices if d.id not in drivers]
        if missing:
            raise ValueError(f"no driver for device(s) {missing}")
        self.mapping = mapping
        self.drivers = drivers
        self.audit: AuditSink = audit if audit is not None else MemoryAudit()
        self.rng = random.Random(seed)
        self.tick_s = tick_s
        self.backoff_base_s = backoff_base_s
        self.backoff_cap_s = backoff_cap_s
        self.fallback_retry_s = fallback_retry_s
        self._mono = monotonic
        self._utcnow = utcnow
        self.cache: dict[str, CachedValue] = {p.id: CachedValue() for p in mapping.points}
        self.devices: dict[str, DeviceState] = {d.id: DeviceState() for d in mapping.devices}
        self.setpoints: dict[str, SetpointState] = {p.id: SetpointState()
                                                    for p in mapping.of_kind(PointKind.setpoint)}
        self.enabled: dict[str, bool | None] = {p.id: None
                                                for p in mapping.of_kind(PointKind.enable)}
        self.counters = RuntimeCounters()
        self.heartbeat_value = 0
        self._locks: dict[str, asyncio.Lock] = {}
        self._tasks: list[asyncio.Task[None]] = []
        self._points = {p.id: p for p in mapping.points}
        self._alive = {p.device: p for p in mapping.of_kind(PointKind.alive_counter)}
        self.started = False
        self._stopping = False
        self._wake: asyncio.Event = asyncio.Event()

    # --- life cycle ------------------------------------------------------------------------------
    async def start(self) -> None:
        """Start a poller per device and the set-point loop (lease, ramp, heartbeat)."""
        if self.started:
            return
        self.started = True
        self._stopping = False
        self._wake = asyncio.Event()
        for d in self.mapping.devices:
            self._tasks.append(asyncio.create_task(self._poll(d), name=f"poll-{d.id}"))
        self._tasks.append(asyncio.create_task(self._loop(), name="setpoint-loop"))

    async def stop(self, *, fall_back: bool = True) -> None:
        """Stop; with ``fall_back`` every set-point still leased runs its fallback first."""
        self._stopping = True          # the loops end by themselves at their next turn
        self._wake.set()
        grace = max((d.call_timeout_s for d in self.drivers.values()), default=1.0) + 0.5
        running: set[asyncio.Task[None]] = set(self._tasks)
        if running:
            _, running = await asyncio.wait(running, timeout=grace)
        while running:                 # a call that outlasts its own bound: cancelled
            for t in running:
                t.cancel()
            _, running = await asyncio.wait(running, timeout=1.0)
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                t.result()
        self._tasks = []
        if fall_back:
            # a connection may have broken meanwhile: a fallback that fails is tried once
            # more on a fresh connection
            for attempt in range(2):
                pending = [pid for pid, st in self.setpoints.items() if not st.fallback_done]
                if not pending:
                    break
                if attempt:
                    for dev in dict.fromkeys(self._points[pid].device for pid in pending):
                        with contextlib.suppress(Exception):
                            await self.drivers[dev].connect()
                now = self._mono()
                for pid in pending:
                    with contextlib.suppress(Exception):
                        await self._fallback(self._points[pid], now, reason="gateway stopping")
            await self._relinquish_own_commands()
        for drv in self.drivers.values():
            with contextlib.suppress(Exception):
                await drv.close()
        self.started = False

    async def _pause(self, seconds: float) -> None:
        """Sleep ``seconds``, or less when :meth:`stop` is called."""
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(seconds):
                await self._wake.wait()

    def _lock(self, device_id: str) -> asyncio.Lock:
        lock = self._locks.get(device_id)
        if lock is None:
            lock = self._locks[device_id] = asyncio.Lock()
        return lock

    # --- polling ---------------------------------------------------------------------------------
    def backoff_s(self, attempt: int, device: Device) -> float:
        """The reconnect delay after ``attempt`` failures [s]: randomised, capped."""
        base = self.backoff_base_s if self.backoff_base_s is not None else \
            min(device.scan_period_s, 1.0)
        return min(self.backoff_cap_s, base * 2.0 ** min(attempt, 30)) * \
            (0.5 + 0.5 * self.rng.random())

    def _readable(self, device_id: str) -> list[Point]:
        return [p for p in self.mapping.points_of(device_id) if p.kind in READ_KINDS]

    async def _poll(self, device: Device) -> None:
        drv = self.drivers[device.id]
        st = self.devices[device.id]
        points = self._readable(device.id)
        while not self._stopping:
            if not st.connected:
                try:
                    async with self._lock(device.id):
                        await drv.connect()
                except (DriverError, OSError) as exc:
                    self._device_down(device, str(exc))
                    delay = self.backoff_s(st.attempts, device)
                    st.attempts += 1
                    st.next_retry_s = delay
                    await self._pause(delay)
                    continue
                # the backoff resets on the first good read, not on the connect: a device
                # that accepts connections and never answers is not asked ever faster
                st.connected = True
                st.connected_mono = self._mono()
                st.alive_last, st.alive_changed_mono, st.alive_counted = None, None, False
            t0 = self._mono()
            try:
                async with self._lock(device.id):
                    readings = await drv.read_many(points)
            except (DriverError, OSError) as exc:
                self._device_down(device, str(exc))
                with contextlib.suppress(Exception):
                    await drv.close()
                delay = self.backoff_s(st.attempts, device)
                st.attempts += 1
                st.next_retry_s = delay
                await self._pause(delay)
                continue
            st.attempts, st.next_retry_s = 0, None
            self.ingest(device, readings)
            await self._pause(max(device.scan_period_s - (self._mono() - t0), 0.0))

    def _device_down(self, device: Device, message: str) -> None:
        st = self.devices[device.id]
        if st.connected or st.lost_mono is None:
            st.lost_mono = self._mono()
        st.connected = False
        st.last_error = message
        for p in self.mapping.points_of(device.id):
            c = self.cache[p.id]
            c.read_quality, c.detail = Quality.comm_fail, message

    def ingest(self, device: Device, readings: dict[str, RawReading]) -> None:
        """Put one poll's readings into the cache (public for tests of bad field values).

        The alive counter goes first: while it says the device's program is not running
        (stopped, or not counted since the connection), the other values are recorded as
        ``stale`` and do not replace the last good ones — a device restarted serving zeros
        never overwrites what was known.
        """
        st = self.devices[device.id]
        st.reads += 1
        now_utc, now = self._utcnow(), self._mono()
        ap = self._alive.get(device.id)
        order = sorted(readings, key=lambda pid: 0 if ap is not None and pid == ap.id else 1)
        problem: str | None = None
        for pid in order:
            r = readings[pid]
            p = self._points[pid]
            c = self.cache[pid]
            c.receive_time = now_utc
            if ap is not None and pid != ap.id and problem is None:
                problem = self._alive_problem(device.id, now) or ""
            if r.error is not None or r.value is None:
                c.read_quality, c.detail = Quality.comm_fail, r.error or "no value"
                continue
            c.raw = r.value
            if not math.isfinite(r.value):
                c.read_quality, c.detail = Quality.out_of_range, f"raw value {r.value} is " \
                                                                 f"not a finite number"
                continue
            eng = p.to_eng(r.value)
            if p.valid_range is not None and not p.valid_range[0] <= eng <= p.valid_range[1]:
                c.read_quality = Quality.out_of_range
                c.detail = f"{eng:g} {p.api_unit_text} lies outside the valid range " \
                           f"[{p.valid_range[0]:g}, {p.valid_range[1]:g}]"
                continue
            if problem:
                c.read_quality, c.detail = Quality.stale, \
                    f"{problem} (read {eng:g} {p.api_unit_text})"
                continue
            c.value, c.read_quality, c.detail = eng, Quality.good, None
            c.source_time = r.source_time or now_utc
            c.good_mono = now
            if p.kind is PointKind.alive_counter:
                if st.alive_last is not None and eng != st.alive_last:
                    st.alive_counted = True
                if st.alive_last is None or eng != st.alive_last:
                    st.alive_changed_mono = now
                st.alive_last = eng
            elif p.kind is PointKind.enable:
                self.enabled[pid] = bool(eng)

    # --- quality ---------------------------------------------------------------------------------
    def _alive_problem(self, device_id: str, now: float) -> str | None:
        ap = self._alive.get(device_id)
        if ap is None:
            return None
        st = self.devices[device_id]
        limit = self.mapping.stale_after_s(ap)
        if st.alive_changed_mono is None:
            return "the device's alive counter has not been read"
        if not st.alive_counted:
            if now - (st.connected_mono or now) > limit:
                return (f"the device's alive counter has not counted since the connection "
                        f"({st.alive_last:g} for {now - st.alive_changed_mono:.1f} s)")
            return "the device's alive counter has not counted yet since the connection"
        if now - st.alive_changed_mono > limit:
            return (f"the device's alive counter stopped at {st.alive_last:g} "
                    f"{now - st.alive_changed_mono:.1f} s ago")
        return None

    def state(self, point_id: str, now: float | None = None) -> PointState:
        """A point's value and quality now."""
        now = self._mono() if now is None else now
        p = self._points[point_id]
        c = self.cache[point_id]
        quality, detail = c.read_quality, c.detail
        if quality is Quality.good:
            limit = self.mapping.stale_after_s(p)
            if c.good_mono is None or now - c.good_mono > limit:
                quality, detail = Quality.stale, f"no good read for more than {limit:g} s"
            elif p.kind is not PointKind.heartbeat:
                # the alive counter too: a counter that stands is not a good value
                problem = self._alive_problem(p.device, now)
                if problem is not None:
                    quality, detail = Quality.stale, problem
        return PointState(value=c.value, quality=quality, source_time=c.source_time,
                          receive_time=c.receive_time, detail=detail)

    def values(self, kinds: Iterable[PointKind] = (PointKind.measurement,)) -> dict[str, PointState]:
        """Every point of ``kinds`` with its value and quality now."""
        now = self._mono()
        wanted = set(kinds)
        return {p.id: self.state(p.id, now) for p in self.mapping.points if p.kind in wanted}

    # --- writes ----------------------------------------------------------------------------------
    def _clamp(self, p: Point, value: float) -> float:
        assert p.limits is not None
        return min(max(value, p.limits[0]), p.limits[1])

    def _ramp_step(self, p: Point, st: SetpointState, target: float, now: float) -> float:
        """The value to write now on the way to ``target`` under ``max_rate_per_s``."""
        if p.max_rate_per_s is None:
            return target
        basis, since = st.written, st.written_mono
        if basis is None:
            c = self.cache[p.id]
            if c.read_quality is not Quality.good or c.good_mono is None or c.value is None:
                return target        # nothing known to ramp from
            basis, since = c.value, c.good_mono
        assert since is not None
        # no idle credit: the time since the last write counts at most one tick of the loop
        # that writes the ramp, so a point left alone for minutes does not jump at once
        room = p.max_rate_per_s * min(max(now - since, 0.0), self.tick_s)
        return basis + max(-room, min(room, target - basis))

    async def _write_confirmed(self, p: Point, value: float) -> tuple[float | None, bool]:
        """Write an engineering value and read it back: (read-back value, confirmed)."""
        drv = self.drivers[p.device]
        raw = p.to_raw(value)
        async with self._lock(p.device):
            await drv.write(p, raw, p.priority)
            back = await drv.read_many([p])
        r = back.get(p.id)
        if r is None or r.value is None or not math.isfinite(r.value):
            return None, False
        rb = p.to_eng(r.value)
        return rb, abs(rb - p.to_eng(raw)) <= p.tolerance(value)

    async def _ensure_enabled(self, device_id: str, reason: str) -> None:
        """Write enable = 1 on the device (with every set-point write: after a PLC restart
        that cleared it the EMS takes control again); audited when it was not set before."""
        for ep in self.mapping.points_of(device_id):
            if ep.kind is not PointKind.enable:
                continue
            was = self.enabled.get(ep.id)
            entry = dict(device=device_id, point=ep.id, action="enable", requested=1.0,
                         written=1.0, reason=reason)
            try:
                rb, ok = await self._write_confirmed(ep, 1.0)
            except (DriverError, OSError) as exc:
                self.audit.record(AuditEntry(self._utcnow(), error=str(exc), confirmed=False,
                                             **entry))  # type: ignore[arg-type]
                raise
            self.enabled[ep.id] = True
            if was is not True:
                self.audit.record(AuditEntry(self._utcnow(), readback=rb, confirmed=ok,
                                             **entry))  # type: ignore[arg-type]

    async def write_setpoints(self, values: dict[str, float], *,
                              reason: str = "controller") -> list[WriteResult]:
        """Write set-points (devices in parallel): clamp, rate-limit, write, read back; renew
        the leases. Unknown or non-set-point names raise ``KeyError`` before anything is
        written."""
        for name in values:
            p = self._points.get(name)
            if p is None or p.kind is not PointKind.setpoint:
                raise KeyError(name)
        by_device: dict[str, list[str]] = {}
        for name in values:
            by_device.setdefault(self._points[name].device, []).append(name)

        async def _device(device_id: str, names: list[str]) -> list[WriteResult]:
            out = []
            try:
                await self._ensure_enabled(device_id, reason)
            except (DriverError, OSError) as exc:
                for name in names:
                    out.append(self._failed_write(name, values[name], f"enable: {exc}", reason))
                return out
            for name in names:
                out.append(await self._write_one(self._points[name], values[name], reason))
            return out

        groups = await asyncio.gather(*(_device(d, n) for d, n in by_device.items()))
        results = {r.point: r for g in groups for r in g}
        return [results[name] for name in values]

    def _failed_write(self, name: str, requested: float, error: str, reason: str) -> WriteResult:
        p = self._points[name]
        st = self.setpoints[name]
        target = self._clamp(p, requested) if math.isfinite(requested) else float("nan")
        now = self._mono()
        st.requested, st.reason = requested, reason
        if math.isfinite(target):
            st.target = target
            st.lease_until = now + self.mapping.lease_s(p)
            st.fallback_done = False
        self.counters.failed_writes += 1
        self.audit.record(AuditEntry(self._utcnow(), p.device, name, "write",
                                     requested=requested if math.isfinite(requested) else None,
                                     confirmed=False, reason=reason, error=error))
        return WriteResult(name, requested, target, None, None, False, False, False, error)

    async def _write_one(self, p: Point, requested: float, reason: str) -> WriteResult:
        st = self.setpoints[p.id]
        if not math.isfinite(requested):
            return self._failed_write(p.id, requested, "not a finite number", reason)
        now = self._mono()
        target = self._clamp(p, requested)
        clamped = target != requested
        st.requested, st.target, st.reason = requested, target, reason
        st.lease_until = now + self.mapping.lease_s(p)
        st.fallback_done = False
        value = self._ramp_step(p, st, target, now)
        limited = abs(value - target) > 1e-12
        return await self._do_write(p, st, value, now, action="write", requested=requested,
                                    clamped=clamped, rate_limited=limited, reason=reason)

    async def _do_write(self, p: Point, st: SetpointState, value: float, now: float, *,
                        action: str, requested: float, clamped: bool, rate_limited: bool,
                        reason: str) -> WriteResult:
        self.counters.writes += 1
        try:
            rb, ok = await self._write_confirmed(p, value)
        except (DriverError, OSError) as exc:
            self.counters.failed_writes += 1
            st.confirmed = False
            self.audit.record(AuditEntry(self._utcnow(), p.device, p.id, action,
                                         requested=requested, written=value, confirmed=False,
                                         clamped=clamped, rate_limited=rate_limited,
                                         reason=reason, error=str(exc)))
            assert st.target is not None
            return WriteResult(p.id, requested, st.target, value, None, False, clamped,
                               rate_limited, str(exc))
        st.written, st.written_mono, st.confirmed = value, now, ok
        if ok:
            self.counters.confirmed_writes += 1
        err = None if ok else (f"read back {rb} {p.api_unit_text}, wrote {value:g} "
                               f"{p.api_unit_text}"
                               if rb is not None else "no read-back value")
        self.audit.record(AuditEntry(self._utcnow(), p.device, p.id, action, requested=requested,
                                     written=value, readback=rb, confirmed=ok, clamped=clamped,
                                     rate_limited=rate_limited, reason=reason, error=err))
        assert st.target is not None
        return WriteResult(p.id, requested, st.target, value, rb, ok, clamped, rate_limited, err)

    async def _relinquish_own_commands(self) -> None:
        """BACnet: the heartbeat and the enable points are commands of the EMS too; on stop they
        are relinquished at their priority (after the set-points' fallbacks, so the enable is
        handed back last), so that no command of the EMS stays in a device's priority arrays —
        what the device does next is what its lower priorities and relinquish defaults say
        (the PLC's own program, its watchdog). Modbus and OPC UA have no priorities: their
        heartbeat simply stops, and an enable is cleared by its set-points' fallbacks."""
        own = [p for p in self.mapping.points
               if p.kind in (PointKind.heartbeat, PointKind.enable)
               and self.mapping.device(p.device).protocol is FieldProtocol.bacnet_ip]
        for p in sorted(own, key=lambda q: q.kind is PointKind.enable):
            try:
                async with self._lock(p.device):
                    await self.drivers[p.device].release(p, p.priority)
            except (DriverError, OSError) as exc:
                self.audit.record(AuditEntry(self._utcnow(), p.device, p.id, "release",
                                             confirmed=False, error=str(exc),
                                             reason="gateway stopping"))
                continue
            if p.kind is PointKind.enable:
                self.enabled[p.id] = None      # the device's, no longer ours
            self.audit.record(AuditEntry(self._utcnow(), p.device, p.id, "release",
                                         reason="gateway stopping: its own command "
                                                "relinquished"))

    # --- lease, ramp, heartbeat ------------------------------------------------------------------
    async def _fallback(self, p: Point, now: float, *, reason: str) -> None:
        st = self.setpoints[p.id]
        kind = p.fallback
        entry = dict(device=p.device, point=p.id, reason=reason)
        try:
            if kind is Fallback.safe_value:
                assert p.safe_value is not None
                rb, ok = await self._write_confirmed(p, p.safe_value)
                st.written, st.written_mono, st.confirmed = p.safe_value, now, ok
                self.audit.record(AuditEntry(self._utcnow(), action="fallback_safe_value",
                                             requested=p.safe_value, written=p.safe_value,
                                             readback=rb, confirmed=ok,
                                             **entry))  # type: ignore[arg-type]
            elif kind is Fallback.release:
                async with self._lock(p.device):
                    await self.drivers[p.device].release(p, p.priority)
                st.written, st.confirmed = None, False
                self.audit.record(AuditEntry(self._utcnow(), action="fallback_release",
                                             written=p.release_value,
                                             **entry))  # type: ignore[arg-type]
            else:
                ep = self.mapping.enable_point_of(p)
                assert ep is not None
                if self.enabled.get(ep.id) is not False:
                    rb, ok = await self._write_confirmed(ep, 0.0)
                    self.enabled[ep.id] = False
                    self.audit.record(AuditEntry(self._utcnow(), p.device, ep.id,
                                                 "fallback_clear_enable", requested=0.0,
                                                 written=0.0, readback=rb, confirmed=ok,
                                                 reason=f"{reason}: lease of {p.id} ended"))
                st.written, st.confirmed = None, False
        except (DriverError, OSError) as exc:
            st.fallback_retry_mono = now + self.fallback_retry_s
            self.audit.record(AuditEntry(self._utcnow(), action=f"fallback_{kind}",
                                         confirmed=False, error=str(exc),
                                         **entry))  # type: ignore[arg-type]
            return
        st.fallback_done = True
        st.target = None
        self.counters.fallbacks += 1

    async def tick(self) -> None:
        """One pass of the set-point loop: leases, ramps (public for tests)."""
        now = self._mono()
        for pid, st in self.setpoints.items():
            p = self._points[pid]
            if not self.devices[p.device].connected:
                continue
            if not st.fallback_done and st.lease_until is not None and now >= st.lease_until:
                if now >= st.fallback_retry_mono:
                    await self._fallback(p, now, reason="lease expired")
                continue
            if st.target is not None and st.written is not None and \
                    abs(st.target - st.written) > 1e-12 and not st.fallback_done:
                value = self._ramp_step(p, st, st.target, now)
                if abs(value - st.written) > 1e-12:
                    await self._do_write(p, st, value, now, action="ramp",
                                         requested=st.requested or st.target, clamped=False,
                                         rate_limited=abs(value - st.target) > 1e-12,
                                         reason=st.reason)

    async def beat(self) -> int:
        """Write the next heartbeat counter to every heartbeat point of a connected device;
        the number of points written (0: none connected, the counter stays)."""
        hbs = [p for p in self.mapping.of_kind(PointKind.heartbeat)
               if self.devices[p.device].connected]
        if not hbs:
            return 0
        self.heartbeat_value += 1
        written = 0
        for p in hbs:
            hi = int(raw_range(p.address.type)[1])
            raw = self.heartbeat_value % (min(hi, 2**31 - 1) + 1)
            c = self.cache[p.id]
            try:
                async with self._lock(p.device):
                    await self.drivers[p.device].write(p, float(raw), p.priority)
            except (DriverError, OSError, DeviceUnavailable) as exc:
                self.counters.heartbeat_failures += 1
                c.read_quality, c.detail = Quality.comm_fail, f"heartbeat write: {exc}"
                continue
            self.counters.heartbeats += 1
            written += 1
            # written, not read: its value is the counter last written, its time the write's
            c.value, c.raw, c.read_quality, c.detail = p.to_eng(float(raw)), float(raw), \
                Quality.good, None
            c.source_time = c.receive_time = self._utcnow()
            c.good_mono = self._mono()
        return written

    async def _loop(self) -> None:
        next_beat = self._mono()
        while not self._stopping:
            try:
                if self._mono() >= next_beat and await self.beat():
                    next_beat = self._mono() + self.mapping.heartbeat_period_s
                await self.tick()
            except Exception:   # the loop must survive anything a device does
                log.exception("set-point loop")
            await self._pause(self.tick_s)
