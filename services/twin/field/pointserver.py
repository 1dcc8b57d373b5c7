"""The one point server of the field protocols: a device of a mapping served with the
values a caller sets, and the faults of a real site.

A :class:`FieldServer` holds one raw value per point of one device. Two callers drive it: the
virtual building (:mod:`services.twin.field.runner`) ``publish``-es what its plant measures and
reads what a client ``written`` into the points it writes; the gateway's driver contract,
fault and served tests (and ``benchmarks/bench_gateway.py``) ``set`` / ``get`` any point.
Faults: :meth:`~FieldServer.stop` (the process dies: connections close, the port refuses),
:meth:`~FieldServer.hang` (connections stay open and requests are never answered),
:meth:`~FieldServer.start` again after a stop (with ``zeros=True`` every value is 0, as a
device restarted without its configuration), and :meth:`~FieldServer.freeze` (values and the
alive counter stop changing). The alive counter, if the mapping has one and ``alive_period_s``
is set, counts up every ``alive_period_s`` (the virtual building's PLC counts its own).

The protocols: Modbus TCP and OPC UA in :mod:`services.twin.field.fieldservers`, BACnet/IP in
:mod:`services.twin.field.bacnet_server`; :func:`services.twin.field.fieldservers.field_server`
picks one by the device's protocol.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import math
from typing import Any

from shared.clock import SiteClock
from shared.fieldmap.mapping import Device, GatewayMapping, Point, PointKind, raw_range

LOOPBACK = "127.0.0.1"
READ_KINDS = (PointKind.measurement, PointKind.alive_counter)
"""The points a site reports (a client reads them)."""
WRITE_KINDS = (PointKind.setpoint, PointKind.heartbeat, PointKind.enable)
"""The points a client writes."""


def to_raw(point: Point, value: float) -> float:
    """Engineering → raw, clipped to the raw type's range (a PLC saturates, it does not wrap);
    a value that is not finite is 0."""
    lo, hi = raw_range(point.address.type)
    raw = point.to_raw(value) if math.isfinite(value) else 0.0
    return min(max(raw, lo), hi)


class HangServer:
    """A TCP listener that accepts connections and never answers (a hung device's network
    stack; the virtual building takes a stopped server's port with it)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._server: asyncio.Server | None = None
        self._writers: list[asyncio.StreamWriter] = []

    async def start(self) -> None:
        async def _swallow(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            self._writers.append(writer)
            with contextlib.suppress(Exception):
                while await reader.read(4096):
                    pass

        self._server = await asyncio.start_server(_swallow, self.host, self.port,
                                                  reuse_address=True)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for w in self._writers:
                w.close()
            with contextlib.suppress(Exception):
                async with asyncio.timeout(1.0):
                    await self._server.wait_closed()
        self._server = None
        self._writers = []


class FieldServer(abc.ABC):
    """One device of a mapping served on loopback (see the module docs)."""

    def __init__(self, mapping: GatewayMapping, device_id: str, *, host: str | None = None,
                 alive_period_s: float | None = 0.2, commands_only: bool = False,
                 clock: SiteClock | None = None) -> None:
        self.mapping = mapping
        # the device's clock: what a protocol that timestamps its values (OPC UA's
        # SourceTimestamp) stamps them with — the site clock, accelerated on a virtual site
        self.clock = clock or SiteClock()
        self.device: Device = mapping.device(device_id)
        self._host = host
        # clients may write only the points a site writes (set-points, heartbeat, enable), as
        # on a real device; the protocols that can say so (OPC UA: read-only variables) do
        self.commands_only = commands_only
        self.points: dict[str, Point] = {p.id: p for p in mapping.points_of(device_id)}
        self.raw: dict[str, float] = {pid: 0.0 for pid in self.points}
        self.alive_period_s = alive_period_s
        self.frozen = False
        self.running = False
        self._hole: HangServer | None = None
        self._ticker: asyncio.Task[None] | None = None
        alive = [p for p in self.points.values() if p.kind is PointKind.alive_counter]
        self.alive_point = alive[0] if alive else None

    @property
    def host(self) -> str:
        """The address served on: ``host`` if given (a virtual building binding elsewhere),
        else the device's own."""
        return self._host or self.device.host

    @property
    def port(self) -> int:
        return self.device.port

    # --- values ----------------------------------------------------------------------------
    async def set(self, point_id: str, value: float) -> None:
        """Set a point's engineering value (stored raw)."""
        await self.set_raw(point_id, self.points[point_id].to_raw(value))

    def get(self, point_id: str) -> float:
        """A point's engineering value (as a client wrote it or :meth:`set` set it)."""
        return self.points[point_id].to_eng(self.get_raw(point_id))

    async def set_raw(self, point_id: str, raw: float) -> None:
        self.raw[point_id] = float(raw)
        await self._push(point_id)

    def get_raw(self, point_id: str) -> float:
        self._pull(point_id)
        return self.raw[point_id]

    async def _push(self, point_id: str) -> None:   # noqa: B027 - hook
        """Copy a raw value into the protocol's storage (where it is not the table itself)."""

    def _pull(self, point_id: str) -> None:   # noqa: B027 - hook
        """Copy a raw value from the protocol's storage."""

    async def zero(self) -> None:
        for pid in self.points:
            await self.set_raw(pid, 0.0)

    # --- the plant's side (the virtual building) ------------------------------------------------
    async def publish(self, values: dict[str, float]) -> None:
        """Engineering values of the points the site reports (measurements, the alive
        counter); others in ``values`` are ignored."""
        for pid, p in self.points.items():
            if p.kind in READ_KINDS and pid in values:
                await self.set_raw(pid, to_raw(p, values[pid]))

    async def written(self) -> dict[str, float]:
        """The engineering values of the points a client writes (set-points, heartbeat,
        enable); nothing while the server is down."""
        if not self.running:
            return {}
        return {pid: self.get(pid) for pid, p in self.points.items() if p.kind in WRITE_KINDS}

    def freeze(self, frozen: bool = True) -> None:
        """Stop (or resume) the alive counter; values only change when a client writes."""
        self.frozen = frozen

    async def _tick(self) -> None:
        assert self.alive_point is not None and self.alive_period_s is not None
        hi = raw_range(self.alive_point.address.type)[1]
        while True:
            await asyncio.sleep(self.alive_period_s)
            if not self.frozen:
                pid = self.alive_point.id
                await self.set_raw(pid, (self.get_raw(pid) + 1) % (min(hi, 2**32 - 1) + 1))

    # --- life cycle ----------------------------------------------------------------------------
    async def start(self, *, zeros: bool = False) -> None:
        """Start serving (again); ``zeros``: every value 0 and the alive counter frozen."""
        if self._hole is not None:
            await self._hole.stop()
            self._hole = None
        if zeros:
            await self.zero()
            self.frozen = True
        if self.running:
            return
        await self._serve()
        self.running = True
        if self.alive_point is not None and self.alive_period_s and self._ticker is None:
            self._ticker = asyncio.create_task(self._tick())

    async def stop(self) -> None:
        """The device dies: connections close, the port refuses."""
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
            self._ticker = None
        if self.running:
            await self._unserve()
        if self._hole is not None:
            await self._hole.stop()
            self._hole = None
        self.running = False

    async def hang(self) -> None:
        """The device hangs: its port accepts connections and never answers (this base
        version closes the open connections; the Modbus and OPC UA servers keep them open
        and stop answering)."""
        await self.stop()
        self._hole = HangServer(self.host, self.port)
        await self._hole.start()

    async def __aenter__(self) -> FieldServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    @abc.abstractmethod
    async def _serve(self) -> None: ...

    @abc.abstractmethod
    async def _unserve(self) -> None: ...
