"""The field-driver interface (issue #12 item 2): one async API for every protocol.

A driver talks to one :class:`~shared.fieldmap.mapping.Device` in **raw** values (the decoded
register or variant value; scaling is the runtime's business):

* ``read_many(points)`` → a :class:`RawReading` per point id. A device that does not answer
  (refused, reset, timeout, bad frame) raises :class:`DeviceUnavailable`; a single point the
  device refuses (Modbus exception response, OPC UA bad status) comes back with ``error`` set.
* ``write(point, raw, priority=None)`` writes one value. ``priority`` is BACnet's write
  priority 1–16 (``None``: the point's own, else 8); drivers of protocols without priorities
  ignore it.
* ``release(point, priority=None)`` hands the point back to local control: BACnet relinquishes
  the priority (writes NULL); Modbus and OPC UA, which have no relinquish, write the point's
  ``release_value`` (the mapping validator requires one for a ``release`` fallback).
* ``health()`` → :class:`DriverHealth`; ``connect()`` / ``close()``.

Every call is bounded by the device's ``timeout_s × (retries + 1)`` (plus a small margin), so a
hung device never blocks its caller longer than that.
"""

from __future__ import annotations

import abc
import asyncio
from collections.abc import Awaitable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TypeVar

from shared.fieldmap.mapping import Device, Point

T = TypeVar("T")

SPLIT_RETRY_READS = 30
"""Polls a request the device refused whole is read point by point before it is tried whole
again (one bad address must not cost a failing request on every poll)."""


class DriverError(Exception):
    """A driver failure."""


class DeviceUnavailable(DriverError):
    """The device did not answer (connection refused or lost, timeout, garbled frame)."""


class PointRefused(DriverError):
    """The device answered but refused this point (illegal address, bad status, read-only)."""


@dataclass(frozen=True)
class RawReading:
    """One point's raw value as read. ``value`` is None when ``error`` says why."""

    value: float | None
    source_time: datetime | None = None    # the device's timestamp, when it gives one
    error: str | None = None


@dataclass
class DriverHealth:
    connected: bool = False
    last_ok_utc: datetime | None = None
    last_error: str | None = None
    last_error_utc: datetime | None = None
    connects: int = 0
    failures: int = 0
    requests: int = 0
    extra: dict[str, float | int | str] = field(default_factory=dict)


class Driver(abc.ABC):
    """The async driver of one device (see the module docs)."""

    def __init__(self, device: Device) -> None:
        self.device = device
        self._health = DriverHealth()

    @property
    def call_timeout_s(self) -> float:
        """The longest one call may take [s]."""
        return self.device.timeout_s * (self.device.retries + 1) + 0.25

    async def _bounded(self, aw: Awaitable[T], what: str) -> T:
        """Run ``aw`` within :attr:`call_timeout_s`; failures become :class:`DeviceUnavailable`."""
        self._health.requests += 1
        try:
            # asyncio.timeout, not wait_for: wait_for of Python 3.11 can swallow a
            # cancellation that arrives as the call completes, and a poller would never stop
            async with asyncio.timeout(self.call_timeout_s):
                result = await aw
        except TimeoutError:
            self._failed(f"{what}: no answer within {self.call_timeout_s:.2f} s")
            raise DeviceUnavailable(self._health.last_error) from None
        except DriverError as exc:
            if isinstance(exc, DeviceUnavailable):
                self._failed(str(exc))
            raise
        except (OSError, ConnectionError, EOFError) as exc:
            self._failed(f"{what}: {type(exc).__name__}: {exc}")
            raise DeviceUnavailable(self._health.last_error) from None
        self._health.last_ok_utc = datetime.now(UTC)
        return result

    def _failed(self, message: str) -> None:
        self._health.failures += 1
        self._health.last_error = f"device {self.device.id!r}: {message}"
        self._health.last_error_utc = datetime.now(UTC)

    def health(self) -> DriverHealth:
        return self._health

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the connection; :class:`DeviceUnavailable` when the device does not answer."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the connection (never raises)."""

    @abc.abstractmethod
    async def read_many(self, points: Sequence[Point]) -> dict[str, RawReading]:
        """Raw values of ``points`` by point id."""

    @abc.abstractmethod
    async def write(self, point: Point, raw: float, priority: int | None = None) -> None:
        """Write one raw value."""

    @abc.abstractmethod
    async def release(self, point: Point, priority: int | None = None) -> None:
        """Hand the point back to local control."""


def release_raw(point: Point) -> float:
    """The raw value a protocol without relinquish writes to release ``point``."""
    if point.release_value is None:
        raise PointRefused(f"point {point.id!r}: its protocol has no relinquish and the mapping "
                           f"gives no release_value")
    return point.to_raw(point.release_value)
