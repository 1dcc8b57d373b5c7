"""OPC UA driver (asyncua ``Client``): one read request for all points, explicit variant types.

Values are written as ``DataValue(Variant(value, <type>))`` with the variant type of the
point's data type (Boolean, Int16, …, Double), so a server with strictly typed variables
accepts them. A bad status code of one node marks that point refused; a timeout or a lost
session raises :class:`~services.gateway.drivers.base.DeviceUnavailable`. Security: the
device's ``security_mode`` ``sign`` / ``sign_and_encrypt`` with its policy, client certificate
and key (and the server certificate when given).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

from asyncua import Client, ua
from asyncua.crypto import security_policies

from services.gateway.drivers.base import (
    DeviceUnavailable,
    Driver,
    PointRefused,
    RawReading,
    release_raw,
)
from services.gateway.mapping import DataType, Device, OpcuaAddress, OpcuaSecurityMode, Point
from shared.schemas.base import TIME_YEAR_MAX, TIME_YEAR_MIN

VARIANT_TYPES: dict[DataType, ua.VariantType] = {
    DataType.bool: ua.VariantType.Boolean,
    DataType.int16: ua.VariantType.Int16,
    DataType.uint16: ua.VariantType.UInt16,
    DataType.int32: ua.VariantType.Int32,
    DataType.uint32: ua.VariantType.UInt32,
    DataType.int64: ua.VariantType.Int64,
    DataType.uint64: ua.VariantType.UInt64,
    DataType.float32: ua.VariantType.Float,
    DataType.float64: ua.VariantType.Double,
}


def variant(raw: float, data_type: DataType) -> ua.Variant:
    """A raw value as the variant of its data type."""
    vt = VARIANT_TYPES[data_type]
    if data_type is DataType.bool:
        return ua.Variant(bool(raw), vt)
    if data_type in (DataType.float32, DataType.float64):
        return ua.Variant(float(raw), vt)
    return ua.Variant(round(raw), vt)


def _addr(point: Point) -> OpcuaAddress:
    if not isinstance(point.address, OpcuaAddress):
        raise PointRefused(f"point {point.id!r} has no OPC UA address")
    return point.address


def _utc(ts: datetime | None) -> datetime | None:
    """A value's source timestamp as aware UTC; None (the read's time is used) where the
    server has none or one outside the API's years — OPC UA's null DateTime is 1601-01-01."""
    if ts is None or not TIME_YEAR_MIN <= ts.year <= TIME_YEAR_MAX:
        return None
    return ts if ts.tzinfo is not None else ts.replace(tzinfo=UTC)


class OpcuaDriver(Driver):
    """One OPC UA server endpoint."""

    def __init__(self, device: Device) -> None:
        super().__init__(device)
        self._client: Client | None = None
        self._nodeids: dict[str, ua.NodeId] = {}

    async def connect(self) -> None:
        await self.close()
        d = self.device
        client = Client(d.url, timeout=d.timeout_s, watchdog_intervall=max(d.timeout_s, 1.0))
        if d.security_mode is not OpcuaSecurityMode.none:
            policy = getattr(security_policies, f"SecurityPolicy{d.security_policy}")
            mode = (ua.MessageSecurityMode.Sign if d.security_mode is OpcuaSecurityMode.sign
                    else ua.MessageSecurityMode.SignAndEncrypt)
            await client.set_security(policy, str(d.certificate), str(d.private_key),
                                      server_certificate=None if d.server_certificate is None
                                      else str(d.server_certificate), mode=mode)
        try:
            await self._bounded(client.connect(), f"connect to {d.url}")
        except DeviceUnavailable:
            await self._quiet_disconnect(client, graceful=False)
            raise
        except ua.UaError as exc:
            await self._quiet_disconnect(client, graceful=False)
            self._failed(f"connect to {d.url}: {exc}")
            raise DeviceUnavailable(self._health.last_error) from None
        self._client = client
        self._health.connected = True
        self._health.connects += 1

    @staticmethod
    async def _quiet_disconnect(client: Client, graceful: bool = True) -> None:
        """Close the session (``graceful``, at most 0.5 s), else or then drop the socket."""
        if graceful:
            try:
                async with asyncio.timeout(0.5):
                    await client.disconnect()
                return
            except Exception:   # the connection is broken already: drop the socket
                pass
        with contextlib.suppress(Exception):
            client.disconnect_socket()

    async def close(self, graceful: bool = True) -> None:
        if self._client is not None:
            await self._quiet_disconnect(self._client, graceful)
        self._client = None
        self._health.connected = False

    async def _abort(self) -> None:
        """After a failed call: drop the connection at once (a broken or hung server would
        not answer a graceful close either)."""
        await self.close(graceful=False)

    def _require(self) -> Client:
        if self._client is None:
            raise DeviceUnavailable(f"device {self.device.id!r}: not connected")
        return self._client

    def _nodeid(self, point: Point) -> ua.NodeId:
        nid = self._nodeids.get(point.id)
        if nid is None:
            nid = self._nodeids[point.id] = ua.NodeId.from_string(_addr(point).node_id)
        return nid

    async def _call(self, what: str, aw: Any) -> Any:
        try:
            return await self._bounded(aw, what)
        except DeviceUnavailable:
            await self._abort()
            raise
        except (ua.UaError, ConnectionError) as exc:
            if isinstance(exc, ua.UaStatusCodeError):
                raise
            self._failed(f"{what}: {type(exc).__name__}: {exc}")
            await self._abort()
            raise DeviceUnavailable(self._health.last_error) from None

    async def read_many(self, points: Sequence[Point]) -> dict[str, RawReading]:
        client = self._require()
        if not points:
            return {}
        nodeids = [self._nodeid(p) for p in points]
        try:
            dvs = await self._call(f"read {len(points)} nodes",
                                   client.uaclient.read_attributes(nodeids,
                                                                   ua.AttributeIds.Value))
        except ua.UaStatusCodeError as exc:
            self._failed(f"read: {exc}")
            await self._abort()
            raise DeviceUnavailable(self._health.last_error) from None
        out: dict[str, RawReading] = {}
        for p, dv in zip(points, dvs, strict=True):
            status = dv.StatusCode
            if status is not None and not status.is_good():
                out[p.id] = RawReading(None, error=f"OPC UA status {status.name}")
                continue
            value = dv.Value.Value if dv.Value is not None else None
            if isinstance(value, bool):
                value = 1.0 if value else 0.0
            if not isinstance(value, int | float):
                out[p.id] = RawReading(None, error=f"OPC UA value {value!r} is not a number")
                continue
            out[p.id] = RawReading(float(value), source_time=_utc(dv.SourceTimestamp))
        return out

    async def write(self, point: Point, raw: float, priority: int | None = None) -> None:
        client = self._require()
        dv = ua.DataValue(variant(raw, _addr(point).type))
        results = await self._call(f"write {point.id}",
                                   client.uaclient.write_attributes([self._nodeid(point)], [dv],
                                                                    ua.AttributeIds.Value))
        status = results[0]
        if not status.is_good():
            raise PointRefused(f"point {point.id!r}: OPC UA write status {status.name}")

    async def release(self, point: Point, priority: int | None = None) -> None:
        await self.write(point, release_raw(point), priority)
