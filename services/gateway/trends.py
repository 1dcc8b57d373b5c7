"""The trend log (issue 29 item 7): every point the gateway reads, sampled at an interval.

:class:`TrendSampler` takes, every ``EMS_GATEWAY_TREND_INTERVAL_S`` (default 60 s) of *site
clock* time — the accelerated clock of a virtual building, the wall clock at a site — one
sample of every point the pollers read (measurements, set-points and enables read back, the
alive counters; not the heartbeat, which is only written): the value and quality the
runtime's cache holds at that instant (:meth:`FieldRuntime.state`), never an extra field
read. A point never read good has the value null; the time of the reading is the runtime's
source time of the value (wall clock) on the site clock. The instants are the multiples of the
interval on the site clock, so two gateways, or a restarted one, sample at the same times; a
slot missed because the loop was late (a busy machine) is skipped, not filled with copies.

:class:`DatastoreTrends` queues the samples and sends them to the datastore's ``POST /trends``
with the gateway's token (scope ``control``, as ``POST /audit``) through
:class:`shared.batch_queue.BatchQueue`: bounded, a sender thread, a backoff while the
datastore is away, and the samples delivered once it is back (idempotent per gateway, point
and time, so a retried batch stores nothing twice).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from typing import Protocol

from services.gateway.runtime import READ_KINDS, FieldRuntime
from services.gateway.settings import GatewaySettings
from shared.batch_queue import BatchQueue
from shared.clients.datastore import DatastoreClient
from shared.clock import SiteClock
from shared.schemas.trends import MAX_TREND_BATCH, TrendSample
from shared.tls import ClientTls
from shared.tokens import TokenSource

log = logging.getLogger("resems.gateway.trends")

_US = 1_000_000
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


def _us(t: datetime) -> int:
    return (t - _EPOCH) // timedelta(microseconds=1)


def _at(us: int) -> datetime:
    return _EPOCH + timedelta(microseconds=us)


class TrendSink(Protocol):
    def record(self, sample: TrendSample) -> None:
        """Take one sample; never blocks the event loop and never raises."""


class TrendSampler:
    """One sample of every read point per interval of site-clock time (see the module doc)."""

    def __init__(self, runtime: FieldRuntime, clock: SiteClock, interval_s: float,
                 sink: TrendSink, gateway: str) -> None:
        if not interval_s > 0:
            raise ValueError("the trend interval must be positive")
        self.runtime = runtime
        self.clock = clock
        self.interval_us = max(round(interval_s * _US), 1)
        self.sink = sink
        self.gateway = gateway
        self.points = [p.id for p in runtime.mapping.points if p.kind in READ_KINDS]
        self.samples = 0
        self.intervals = 0
        self.skipped = 0
        """Slots passed while the loop was late (each sampled at most once, never copied)."""
        self._stop = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    def sample(self, at: datetime) -> list[TrendSample]:
        """Every read point's sample at site time ``at``, handed to the sink."""
        now = self.runtime._mono()
        out = []
        for pid in self.points:
            s = self.runtime.state(pid, now)
            value: float | None = None
            read: datetime | None = None
            if s.source_time is not None and s.value is not None and math.isfinite(s.value):
                value, read = float(s.value), self.clock.to_sim(s.source_time)
            out.append(TrendSample(gateway=self.gateway, point=pid, time_utc=at, value=value,
                                   quality=s.quality, read_utc=read))
        for sample in out:
            self.sink.record(sample)
        self.samples += len(out)
        self.intervals += 1
        return out

    def next_slot_us(self, now: datetime) -> int:
        """The first sampling instant after ``now`` [µs since the epoch, site clock]."""
        return (_us(now) // self.interval_us + 1) * self.interval_us

    async def run(self) -> None:
        """Sample at every slot until :meth:`stop`."""
        slot = self.next_slot_us(self.clock.now())
        while not self._stop.is_set():
            wall_left = (self.clock.to_wall(_at(slot)) - datetime.now(UTC)).total_seconds()
            if wall_left > 0:
                # a held clock's to_wall is a lower bound: wake, look at the clock again
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(wall_left):
                        await self._stop.wait()
                continue
            now_us = _us(self.clock.now())
            if now_us < slot:                  # a held clock that has not started
                continue
            due = now_us // self.interval_us * self.interval_us
            self.skipped += (due - slot) // self.interval_us
            try:
                self.sample(_at(due))
            except Exception:   # the trend log must never stop the gateway
                log.exception("gateway %s: trend sample at %s", self.gateway,
                              _at(due).isoformat())
            slot = due + self.interval_us

    def start(self) -> None:
        self._stop.clear()
        self._task = asyncio.create_task(self.run(), name="trend-sampler")

    async def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None


class DatastoreTrends:
    """Samples into a :class:`~shared.batch_queue.BatchQueue` whose sender posts them to
    the datastore (see the module docs). ``max_queue``: 100,000 samples — a site of 50
    points at one a minute rides out a datastore outage of 33 hours."""

    def __init__(self, datastore_url: str | None, token: str | TokenSource | None,
                 gateway: str, *, client_factory: Callable[[], DatastoreClient] | None = None,
                 max_queue: int = 100_000, flush_s: float = 0.5, max_backoff_s: float = 30.0,
                 tls: ClientTls | None = None) -> None:
        self.gateway = gateway
        self._factory = client_factory or (lambda: DatastoreClient(datastore_url, token=token,
                                                                   timeout_s=10.0, tls=tls))
        self._client: DatastoreClient | None = None
        self.queue: BatchQueue[TrendSample] = BatchQueue(
            f"gateway {gateway}: trends", self._send, key=_sample_key,
            target=datastore_url or "the datastore", max_queue=max_queue,
            max_batch=MAX_TREND_BATCH, flush_s=flush_s, max_backoff_s=max_backoff_s)

    def _send(self, batch: list[TrendSample]) -> None:
        if self._client is None:        # made in the sender thread, on first use
            self._client = self._factory()
        self._client.write_trends(batch)

    def record(self, sample: TrendSample) -> None:
        self.queue.record(sample)

    def start(self) -> None:
        self.queue.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Send what is queued (one more try, for up to ``timeout_s``), then stop."""
        self.queue.close(timeout_s)
        if self._client is not None:
            self._client.close()


def _sample_key(s: TrendSample) -> str:
    return f"{s.gateway}\x00{s.point}\x00{_us(s.time_utc)}"


class TrendLog:
    """The sampler and its datastore queue, as the gateway app runs them."""

    def __init__(self, sampler: TrendSampler, remote: DatastoreTrends) -> None:
        self.sampler = sampler
        self.remote = remote

    async def stop(self) -> None:
        await self.sampler.stop()

    def close(self, timeout_s: float = 5.0) -> None:
        self.remote.close(timeout_s)


def start_trend_log(settings: GatewaySettings, runtime: FieldRuntime, clock: SiteClock,
                    gateway: str) -> TrendLog | None:
    """Start sampling into the datastore (in the running event loop); None when
    ``EMS_GATEWAY_TREND_INTERVAL_S`` is 0 or the gateway keeps no datastore link
    (``EMS_GATEWAY_AUDIT_TO_DATASTORE=false``)."""
    if settings.gateway_trend_interval_s <= 0 or not settings.gateway_audit_to_datastore:
        return None
    remote = DatastoreTrends(settings.datastore_url, settings.client_token(), gateway,
                             tls=settings.client_tls())
    remote.start()
    sampler = TrendSampler(runtime, clock, settings.gateway_trend_interval_s, remote, gateway)
    sampler.start()
    log.info("gateway %s: trend log of %d points every %g s (site clock) to %s", gateway,
             len(sampler.points), settings.gateway_trend_interval_s, settings.datastore_url)
    return TrendLog(sampler, remote)
