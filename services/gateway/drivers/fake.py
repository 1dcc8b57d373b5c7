"""An in-memory field device and its driver, for tests and a gateway without hardware.

:class:`FakeField` holds raw values by point id and the faults a test switches on: ``down``
(refuses every call at once), ``hung`` (every call waits past the driver's timeout),
``refused`` point ids (answered with an error). The driver honours the same timeout bound as
the real ones.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass, field

from services.gateway.drivers.base import (
    DeviceUnavailable,
    Driver,
    PointRefused,
    RawReading,
    release_raw,
)
from shared.fieldmap.mapping import Device, Point


@dataclass
class FakeField:
    """The state of a fake device (raw values by point id) and its faults."""

    values: dict[str, float] = field(default_factory=dict)
    down: bool = False
    hung: bool = False
    refused: set[str] = field(default_factory=set)
    writes: list[tuple[str, float]] = field(default_factory=list)
    released: list[str] = field(default_factory=list)


class FakeDriver(Driver):
    def __init__(self, device: Device, fake: FakeField | None = None) -> None:
        super().__init__(device)
        self.field = fake if fake is not None else FakeField()
        self._connected = False

    async def _gate(self, what: str) -> None:
        async def _wait() -> None:
            if self.field.hung:
                await asyncio.sleep(self.call_timeout_s * 2)
            if self.field.down:
                raise ConnectionRefusedError("connection refused")

        await self._bounded(_wait(), what)

    async def connect(self) -> None:
        self._connected = False
        await self._gate("connect")
        self._connected = True
        self._health.connected = True
        self._health.connects += 1

    async def close(self) -> None:
        self._connected = False
        self._health.connected = False

    def _require(self) -> None:
        if not self._connected:
            raise DeviceUnavailable(f"device {self.device.id!r}: not connected")

    async def _checked(self, what: str) -> None:
        self._require()
        try:
            await self._gate(what)
        except DeviceUnavailable:
            await self.close()
            raise

    async def read_many(self, points: Sequence[Point]) -> dict[str, RawReading]:
        await self._checked(f"read {len(points)} points")
        out = {}
        for p in points:
            if p.id in self.field.refused or p.id not in self.field.values:
                out[p.id] = RawReading(None, error="illegal address")
            else:
                out[p.id] = RawReading(self.field.values[p.id])
        return out

    async def write(self, point: Point, raw: float, priority: int | None = None) -> None:
        await self._checked(f"write {point.id}")
        if point.id in self.field.refused:
            raise PointRefused(f"point {point.id!r}: illegal address")
        self.field.values[point.id] = float(raw)
        self.field.writes.append((point.id, float(raw)))

    async def release(self, point: Point, priority: int | None = None) -> None:
        await self.write(point, release_raw(point), priority)
        self.field.released.append(point.id)
