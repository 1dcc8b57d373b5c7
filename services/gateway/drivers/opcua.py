"""OPC UA driver (asyncua ``Client``): one read request for all points, explicit variant types.

Values are written as ``DataValue(Variant(value, <type>))`` with the variant type of the
point's data type (Boolean, Int16, …, Double), so a server with strictly typed variables
accepts them. A bad status code of one node marks that point refused; a timeout or a lost
session raises :class:`~services.gateway.drivers.base.DeviceUnavailable`. Security: the
device's ``security_mode`` ``sign`` / ``sign_and_encrypt`` with its policy, client certificate
and key, and the server's certificate **pinned** (``server_certificate``): before each secure
connection the endpoint's certificate is fetched and compared, and a server offering another
one is refused with "the server's certificate does not match the pinned one" (without the
check the channel would only time out: the server cannot read what was encrypted for the
pinned key). A secure device without a pin is refused by the mapping unless
``trust_any_server: true``, which is logged as a warning at every connect. Identity: a
``username`` with its password from the mapping (``password`` or ``password_file``) or the
gateway's ``EMS_GATEWAY_OPCUA_PASSWORD`` (``_FILE``); the password is never logged.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import logging
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

from asyncua import Client, ua
from asyncua.crypto import security_policies, uacrypto

from services.gateway.drivers.base import (
    DeviceUnavailable,
    Driver,
    DriverError,
    PointRefused,
    RawReading,
    release_raw,
)
from shared.clock import SiteClock
from shared.fieldmap.mapping import DataType, Device, OpcuaAddress, OpcuaSecurityMode, Point
from shared.schemas.base import TIME_YEAR_MAX, TIME_YEAR_MIN
from shared.settings import read_secret_file

log = logging.getLogger("resems.gateway")
# asyncua's client logs every request it sends at DEBUG, the ActivateSession request with the
# user's password among them (in clear over a channel without message security): never below
# INFO, whatever the root logger's level
logging.getLogger("asyncua.client.ua_client").setLevel(logging.INFO)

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


def certificate_der(data: bytes) -> bytes:
    """A certificate file's content (PEM or DER) as DER."""
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    if b"-----BEGIN" in data:
        return x509.load_pem_x509_certificate(data).public_bytes(Encoding.DER)
    return x509.load_der_x509_certificate(data).public_bytes(Encoding.DER)


def _first_der(data: bytes) -> bytes:
    """The server's own certificate of what an endpoint offers (a certificate or a chain)."""
    from cryptography.hazmat.primitives.serialization import Encoding

    return uacrypto.x509_from_der(data).public_bytes(Encoding.DER)


def _fingerprint(der: bytes) -> str:
    return hashlib.sha256(der).hexdigest()[:16]


class OpcuaDriver(Driver):
    """One OPC UA server endpoint."""

    def __init__(self, device: Device, *, password: str | None = None,
                 clock: SiteClock | None = None) -> None:
        super().__init__(device)
        # the site clock the server stamps its values with (accelerated on a virtual site):
        # a SourceTimestamp is turned into the wall time the gateway keeps its times in
        self._clock = clock or SiteClock()
        self._client: Client | None = None
        self._nodeids: dict[str, ua.NodeId] = {}
        self._password: str | None = None
        if device.username is not None:
            if device.password is not None:
                self._password = device.password.get_secret_value()
            elif device.password_file is not None:
                self._password = read_secret_file(f"device {device.id!r} password_file",
                                                  str(device.password_file))
            else:
                self._password = password
            if self._password is None:
                raise DriverError(f"device {device.id!r}: user {device.username!r} has no "
                                  f"password (password_file in the mapping, or "
                                  f"EMS_GATEWAY_OPCUA_PASSWORD / _FILE)")
        self._pinned: bytes | None = None
        if device.server_certificate is not None:
            try:
                self._pinned = certificate_der(device.server_certificate.read_bytes())
            except (OSError, ValueError) as exc:
                raise DriverError(f"device {device.id!r}: server_certificate "
                                  f"{str(device.server_certificate)!r} is not a certificate "
                                  f"file ({exc})") from None
            if device.security_mode is OpcuaSecurityMode.none:
                log.warning("device %r: user %r over a channel without message security: "
                            "the password is protected only as the server's user token "
                            "policy asks (security_mode sign_and_encrypt protects it)",
                            device.id, device.username)
        if device.trust_any_server:
            self._health.extra["trust_any_server"] = 1

    def _mode(self) -> ua.MessageSecurityMode:
        return (ua.MessageSecurityMode.Sign if self.device.security_mode is OpcuaSecurityMode.sign
                else ua.MessageSecurityMode.SignAndEncrypt)

    async def _check_pin(self, policy: Any) -> None:
        """Ask the endpoint (unsecured GetEndpoints) which certificate it offers for the mode
        and policy; another one than the pinned one is refused as such, not as a timeout."""
        d = self.device
        assert self._pinned is not None
        probe = Client(d.url, timeout=d.timeout_s)
        endpoints = await self._bounded(probe.connect_and_get_server_endpoints(),
                                        f"get the endpoints of {d.url}")
        offered = [e for e in endpoints if e.SecurityMode == self._mode()
                   and e.SecurityPolicyUri == policy.URI]
        if not offered:
            self._failed(f"connect to {d.url}: the server offers no endpoint with "
                         f"{d.security_policy} {d.security_mode.value}")
            raise DeviceUnavailable(self._health.last_error)
        certs = {_first_der(e.ServerCertificate) for e in offered if e.ServerCertificate}
        if self._pinned not in certs:
            theirs = ", ".join(sorted(_fingerprint(c) for c in certs)) or "none"
            self._failed(f"connect to {d.url}: the server's certificate does not match the "
                         f"pinned one (pinned SHA-256 {_fingerprint(self._pinned)}…, the "
                         f"server's {theirs}…)")
            raise DeviceUnavailable(self._health.last_error)

    async def connect(self) -> None:
        await self.close()
        d = self.device
        client = Client(d.url, timeout=d.timeout_s, watchdog_intervall=max(d.timeout_s, 1.0))
        if d.username is not None:
            client.set_user(d.username)
            client.set_password(self._password or "")
        if d.security_mode is not OpcuaSecurityMode.none:
            policy = getattr(security_policies, f"SecurityPolicy{d.security_policy}")
            if self._pinned is not None:
                await self._check_pin(policy)
            else:
                log.warning("device %r: trust_any_server — the certificate of the OPC UA "
                            "server at %s is NOT checked: whoever answers there is trusted",
                            d.id, d.url)
            try:
                await self._bounded(client.set_security(
                    policy, str(d.certificate), str(d.private_key),
                    server_certificate=self._pinned, mode=self._mode()),
                    f"secure channel to {d.url}")
            except (ua.UaError, ValueError) as exc:
                self._failed(f"connect to {d.url}: {type(exc).__name__}: {exc}")
                raise DeviceUnavailable(self._health.last_error) from None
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
            source = _utc(dv.SourceTimestamp)
            if source is not None:
                source = self._clock.to_wall(source)
            out[p.id] = RawReading(float(value), source_time=source)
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
