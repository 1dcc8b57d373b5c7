"""BACnet/IP driver (bacpypes3): ReadPropertyMultiple, write priorities and relinquish, COV.

The driver is a BACnet device of its own — one bacpypes3 application, one UDP socket at
``bacnet.local_address`` (by default an ephemeral port on 127.0.0.1 for a device on loopback) —
and talks to one device at the mapping's ``host:port`` by unicast. Nothing is broadcast: the
device is never discovered with Who-Is, a routed device's router is configured
(``bacnet.router``) rather than asked for with Who-Is-Router-To-Network.

* ``connect`` builds the application (a foreign device registered with ``bacnet.bbmd`` when
  set) and reads the device object ``bacnet.device_instance``: its
  ``protocol-services-supported`` say whether the device takes ReadPropertyMultiple and
  SubscribeCOV. A device that does not answer raises
  :class:`~services.gateway.drivers.base.DeviceUnavailable`; UDP has no connection, so a
  stopped device shows as a timeout, like a hung one.
* ``read_many`` reads with ReadPropertyMultiple, ``bacnet.max_properties_per_request`` at a
  time; a device that rejects the service is read with single ReadProperty requests from then
  on, one that aborts for size with smaller requests. A property the device refuses comes back
  with its BACnet error. With ``bacnet.cov`` the present values of measurements, set-points and
  the enable point come from the device's change-of-value notifications (unconfirmed; made by a
  task beside the reads, each renewed at half its lifetime and made anew after a reconnect or
  when the device's ``time-of-device-restart`` changed, since a restarted device forgets its
  subscribers); a point just written is read from the device once (its read-back), and the
  alive counter is always read, so every call makes at least one request and a dead device
  never looks alive behind its last notifications.
* ``write`` is a WriteProperty at the point's priority (default 8); ``release`` writes NULL at
  that priority — the relinquish that hands the point to the next priority in use (the site's
  own program) or to the object's relinquish default.

bacpypes3 raises BACnet's errors, rejects and aborts as ``ErrorRejectAbortNack``, which
derives from ``BaseException``: every request here catches them (and any other exception of
the stack), an abort for no answer becomes ``DeviceUnavailable``, the rest ``PointRefused``,
so none can end the runtime's scan loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from bacpypes3.apdu import (
    AbortPDU,
    AbortReason,
    ConfirmedCOVNotificationRequest,
    ErrorPDU,
    ErrorRejectAbortNack,
    RejectPDU,
    RejectReason,
    SimpleAckPDU,
    SubscribeCOVRequest,
    UnconfirmedCOVNotificationRequest,
)
from bacpypes3.app import Application
from bacpypes3.basetypes import ErrorType, HostNPort, IPMode, PropertyIdentifier, ServicesSupported
from bacpypes3.local.device import DeviceObject
from bacpypes3.local.networkport import NetworkPortObject
from bacpypes3.pdu import Address
from bacpypes3.primitivedata import Null, ObjectIdentifier
from bacpypes3.vendor import get_vendor_info

from services.gateway.drivers.base import (
    SPLIT_RETRY_READS,
    DeviceUnavailable,
    Driver,
    DriverError,
    DriverHealth,
    PointRefused,
    RawReading,
)
from shared.fieldmap.mapping import BacnetAddress, Device, Point, PointKind

log = logging.getLogger("resems.gateway.bacnet")

T = TypeVar("T")

VENDOR_ID = 999
"""The vendor identifier of the gateway's own device object: BACpypes' (resEMS has none)."""
ASHRAE_VENDOR = 0   # the standard object types, how the driver decodes what a device sends
PRESENT_VALUE = "present-value"
COV_KINDS = (PointKind.measurement, PointKind.setpoint, PointKind.enable)
"""The points read from COV notifications when the device offers them; the alive counter is
always polled — it is how a device that stopped answering, or restarted, is told apart from
one whose values just did not change."""
SUBSCRIBE_AT_ONCE = 4
"""COV subscriptions in flight at once: a few amortise the round trips; a burst of dozens
outlasted the timeout of a small device (and of this process's own event loop)."""
COV_CHECK_S = 0.25
"""How often the subscriber task looks for subscriptions to make or renew [s]."""
_NO_ANSWER = {int(AbortReason.noResponse), int(AbortReason.tsmTimeout),
              int(AbortReason.serverTimeout)}
_TOO_LARGE = {int(AbortReason.segmentationNotSupported), int(AbortReason.bufferOverflow),
              int(AbortReason.apduTooLong)}


class ServiceRefused(PointRefused):
    """The device rejected the service itself (``unrecognized-service``)."""


class TooLarge(PointRefused):
    """The request or its answer was too large for the device (an abort or reject for size)."""


@dataclass(frozen=True)
class _Target:
    objid: ObjectIdentifier
    prop: PropertyIdentifier

    @property
    def key(self) -> tuple[int, int, int]:
        return int(self.objid[0]), int(self.objid[1]), int(self.prop)


@dataclass
class _Subscription:
    target: _Target
    renew_mono: float


def _address(point: Point) -> BacnetAddress:
    if not isinstance(point.address, BacnetAddress):
        raise PointRefused(f"point {point.id!r} has no BACnet address")
    return point.address


def bacnet_value(point: Point, raw: float) -> Any:
    """A raw value as the present value of the point's object type (what a write sends)."""
    kind = _address(point).object_type.split("-")[0]
    if kind == "binary":
        return "active" if raw else "inactive"
    if kind == "multi":
        return round(raw)
    return float(raw)


def raw_number(value: Any) -> float | None:
    """A decoded BACnet value as a raw number (active/inactive → 1/0); None if not a number."""
    if isinstance(value, bool | int | float) and not isinstance(value, Null):
        return float(value)
    return None


def _quiet_after_close(udp: Any) -> None:
    """Send nothing once the socket is closed: a request still pending in bacpypes3 when the
    driver closes would make asyncio fail on the closed transport in a task of its own."""
    send = udp.indication

    async def indication(pdu: Any) -> None:
        transport = getattr(udp, "local_transport", None)
        if transport is None or not transport.is_closing():
            await send(pdu)

    udp.indication = indication


def _consume(task: asyncio.Future[Any]) -> None:
    if not task.cancelled():
        task.exception()   # retrieved: an abort that came after the caller gave up is no error


async def _shielded(aw: Awaitable[T]) -> T:
    """``aw`` in a task of its own that a caller's timeout does not cancel.

    bacpypes3 completes a request's future when its own timer aborts the request; a future
    cancelled by the caller's timeout just before that makes its timer task fail
    (``InvalidStateError``, "Task exception was never retrieved"). Shielded, the request runs
    to bacpypes3's abort and its outcome is dropped if nobody waits any more."""
    task = asyncio.ensure_future(aw)
    task.add_done_callback(_consume)
    return await asyncio.shield(task)


def _describe(exc: ErrorRejectAbortNack) -> str:
    if isinstance(exc, ErrorPDU):
        return f"BACnet error {getattr(exc, 'errorClass', '?')}/{getattr(exc, 'errorCode', '?')}"
    kind = "reject" if isinstance(exc, RejectPDU) else "abort"
    return f"BACnet {kind} {exc.reason}"


class _GatewayApplication(Application):
    """bacpypes3's application with COV notifications handed to the driver."""

    cov_sink: Any = None   # callable(source, process id, object id, values)

    async def do_UnconfirmedCOVNotificationRequest(
            self, apdu: UnconfirmedCOVNotificationRequest) -> None:
        if self.cov_sink is not None:
            self.cov_sink(apdu.pduSource, apdu.subscriberProcessIdentifier,
                          apdu.monitoredObjectIdentifier, apdu.listOfValues)

    async def do_ConfirmedCOVNotificationRequest(
            self, apdu: ConfirmedCOVNotificationRequest) -> None:
        if self.cov_sink is not None:
            self.cov_sink(apdu.pduSource, apdu.subscriberProcessIdentifier,
                          apdu.monitoredObjectIdentifier, apdu.listOfValues)
        await self.response(SimpleAckPDU(context=apdu))


class BacnetDriver(Driver):
    """One BACnet/IP device (see the module docs)."""

    def __init__(self, device: Device) -> None:
        super().__init__(device)
        if device.bacnet is None:
            raise DriverError(f"device {device.id!r}: a BACnet/IP device needs bacnet settings")
        self.cfg = device.bacnet
        self.peer = Address(f"{self.cfg.network}:{device.host}:{device.port}"
                            if self.cfg.network is not None else f"{device.host}:{device.port}")
        self._device_objid = ObjectIdentifier(("device", self.cfg.device_instance))
        self._app: _GatewayApplication | None = None
        self._answering = False          # the last request was answered
        self._broken = False             # a request went unanswered: reconnect first
        self._targets: dict[str, _Target] = {}
        self.read_multiple = False       # ReadPropertyMultiple in use on this connection
        self.cov = False                 # COV subscriptions in use on this connection
        self._chunk = self.cfg.max_properties_per_request
        self._process_id = 0
        self._subs: dict[tuple[int, int], _Subscription] = {}
        self._cov_wanted: dict[tuple[int, int], _Target] = {}
        self._cov_task: asyncio.Task[None] | None = None
        self._cov_values: dict[tuple[int, int], float] = {}
        self._cov_refused: set[tuple[int, int]] = set()
        self._read_from_device: set[tuple[int, int]] = set()   # written since the last read
        self._restart_stamp: Any = None
        # properties a device refused a whole request for → polls they are read alone
        self._alone: dict[tuple[int, int, int], int] = {}
        self.notifications = 0
        self.restarts_seen = 0

    # --- requests ----------------------------------------------------------------------------
    def _error(self, exc: ErrorRejectAbortNack, what: str) -> DriverError:
        if isinstance(exc, AbortPDU) and int(exc.reason) in _NO_ANSWER:
            d = self.device
            return DeviceUnavailable(f"{what}: no answer within {d.timeout_s:g} s "
                                     f"({d.retries + 1} attempt(s))")
        msg = f"{what}: {_describe(exc)}"
        if isinstance(exc, RejectPDU) and int(exc.reason) == int(RejectReason.unrecognizedService):
            return ServiceRefused(msg)
        if (isinstance(exc, AbortPDU) and int(exc.reason) in _TOO_LARGE) or (
                isinstance(exc, RejectPDU) and int(exc.reason) == int(RejectReason.bufferOverflow)):
            return TooLarge(msg)
        return PointRefused(msg)

    async def _request(self, what: str, aw: Awaitable[T], *, breaks: bool = True) -> T:
        """One request, bounded; BACnet's errors as driver errors (see the module docs).

        A request that gets no answer breaks the connection, as a timeout closes a Modbus or
        OPC UA one: the calls after it fail at once until the next ``connect``, so a hung
        device costs one timeout, not one per call (``breaks=False``: the background COV
        subscriptions, whose timeout the reads will confirm or not)."""
        async def _answer() -> T:
            try:
                return await _shielded(aw)
            except ErrorRejectAbortNack as exc:   # BaseException: caught by name
                raise self._error(exc, what) from None
            except DriverError:
                raise
            except (OSError, ConnectionError):
                raise
            except Exception as exc:   # the stack's own failures must not reach the scan loop
                log.warning("BACnet stack failed: %s", what, exc_info=True)
                raise DeviceUnavailable(f"{what}: BACnet stack: {type(exc).__name__}: "
                                        f"{exc}") from None

        try:
            result = await self._bounded(_answer(), what)
        except DeviceUnavailable:
            self._answering = False
            self._broken = self._broken or breaks
            raise
        self._answering = True
        return result

    def _require(self) -> _GatewayApplication:
        if self._app is None or self._broken:
            self._health.connected = False
            raise DeviceUnavailable(f"device {self.device.id!r}: not connected"
                                    + (" (a request went unanswered)" if self._broken else ""))
        return self._app

    def _target(self, point: Point) -> _Target:
        t = self._targets.get(point.id)
        if t is None:
            a = _address(point)
            try:
                t = _Target(ObjectIdentifier((a.object_type, a.instance)),
                            PropertyIdentifier(a.prop))
            except (ValueError, TypeError) as exc:
                raise PointRefused(f"point {point.id!r}: {a.object_type} {a.instance} "
                                   f"{a.prop}: {exc}") from None
            self._targets[point.id] = t
        return t

    # --- connection ----------------------------------------------------------------------------
    def _new_app(self) -> _GatewayApplication:
        d, cfg = self.device, self.cfg
        device_object = DeviceObject(
            objectIdentifier=("device", cfg.local_device_instance),
            objectName=f"resems-gateway-{d.id}", vendorIdentifier=VENDOR_ID,
            # the stack's own retries and timeout: the device's, so that its abort for no
            # answer comes before the driver's bound
            apduTimeout=max(1, round(d.timeout_s * 1000)), numberOfApduRetries=d.retries)
        port_object = NetworkPortObject(
            d.bacnet_local_address, objectIdentifier=("network-port", 1),
            objectName="NetworkPort-1", networkNumber=cfg.local_network or 0,
            networkNumberQuality="configured" if cfg.local_network else "unknown")
        if cfg.bbmd is not None:
            port_object.bacnetIPMode = IPMode.foreign
            port_object.fdBBMDAddress = HostNPort(cfg.bbmd)
            port_object.fdSubscriptionLifetime = cfg.foreign_ttl_s
        app = _GatewayApplication.from_object_list([device_object, port_object])
        app.cov_sink = self._on_cov
        for link in app.link_layers.values():
            _quiet_after_close(link.server)
        return app

    async def connect(self) -> None:
        await self.close()
        try:
            app = self._new_app()
        except (ValueError, TypeError, RuntimeError, OSError) as exc:
            self._failed(f"BACnet stack: {type(exc).__name__}: {exc}")
            raise DeviceUnavailable(self._health.last_error) from None
        self._app, self._broken = app, False
        self._process_id = self._health.connects % 4194303 + 1
        self.read_multiple, self.cov, self._chunk = False, False, self.cfg.max_properties_per_request
        self._subs.clear()
        self._cov_wanted.clear()
        self._cov_values.clear()
        self._cov_refused.clear()
        self._read_from_device.clear()
        self._restart_stamp = None
        try:
            await self._identify(app)
        except DriverError:
            await self.close(graceful=False)
            raise
        self._health.connected = True
        self._health.connects += 1
        self._health.extra.update(read_multiple=int(self.read_multiple), cov=int(self.cov))

    async def _identify(self, app: _GatewayApplication) -> None:
        """Route to the device (if routed), read its device object: what it offers."""
        where = f"device {self.cfg.device_instance} at {self.peer}"

        def unavailable(message: str) -> DeviceUnavailable:
            self._failed(message)
            return DeviceUnavailable(self._health.last_error)

        if self.cfg.router is not None:
            assert self.cfg.network is not None
            try:
                await app.nsap.update_router_references(self.cfg.local_network,
                                                        Address(self.cfg.router),
                                                        [self.cfg.network])
            except (RuntimeError, ValueError) as exc:
                raise unavailable(f"route to network {self.cfg.network}: {exc}") from None
        try:
            services = await self._request(f"read {where}", app.read_property(
                self.peer, self._device_objid, "protocol-services-supported"))
        except PointRefused as exc:   # answered, but not as the device configured
            raise unavailable(f"{exc} (is bacnet.device_instance right?)") from None
        if not isinstance(services, ServicesSupported):
            raise unavailable(f"read {where}: protocol-services-supported is {services!r}")
        self.read_multiple = self.cfg.read_multiple and \
            bool(services[ServicesSupported.readPropertyMultiple])
        self.cov = self.cfg.cov and bool(services[ServicesSupported.subscribeCOV])
        if self.cov:
            self._restart_stamp = await self._restart_time()

    async def _restart_time(self) -> Any:
        """The device's ``time-of-device-restart``, None when it does not have one."""
        try:
            return await self._request("read time-of-device-restart", self._require().read_property(
                self.peer, self._device_objid, "time-of-device-restart"))
        except PointRefused:
            return None

    async def close(self, graceful: bool = True) -> None:
        app, self._app = self._app, None
        self._health.connected = False
        if app is None:
            return
        task, self._cov_task = self._cov_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if graceful and self._answering and self._subs:
            await self._unsubscribe_all(app)
        with contextlib.suppress(Exception):
            for link in app.link_layers.values():
                if hasattr(link, "unregister") and self.cfg.bbmd is not None:
                    link.unregister()   # leave the BBMD's foreign-device table
        with contextlib.suppress(Exception):
            app.close()
        self._subs.clear()
        self._answering = False

    async def _unsubscribe_all(self, app: _GatewayApplication) -> None:
        """Cancel the COV subscriptions (a device has few slots), at most half a second."""
        async def cancel(sub: _Subscription) -> None:
            with contextlib.suppress(Exception, ErrorRejectAbortNack):
                await _shielded(app.request(SubscribeCOVRequest(
                    subscriberProcessIdentifier=self._process_id,
                    monitoredObjectIdentifier=sub.target.objid, destination=self.peer)))

        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(min(0.5, self.call_timeout_s)):
                await asyncio.gather(*(cancel(s) for s in self._subs.values()))

    def health(self) -> DriverHealth:
        status = self.bbmd_registration()
        if status is not None:
            self._health.extra["bbmd_registration"] = status
        return self._health

    def bbmd_registration(self) -> int | None:
        """The foreign-device registration status: 0 registered, -1 pending, -2 none, > 0 a
        BVLL result code; None without a BBMD or connection."""
        if self._app is None or self.cfg.bbmd is None:
            return None
        for link in self._app.link_layers.values():
            status = getattr(link, "bbmdRegistrationStatus", None)
            if status is not None:
                return int(status)
        return None

    # --- reads ---------------------------------------------------------------------------------
    async def _read_one(self, t: _Target) -> tuple[Any, str | None]:
        app = self._require()
        try:
            value = await self._request(f"read {t.objid[0]} {t.objid[1]} {t.prop}",
                                        app.read_property(self.peer, t.objid, t.prop))
        except PointRefused as exc:
            return None, str(exc)
        return value, None

    async def _read_multiple(self, targets: list[_Target]) -> dict[tuple[int, int, int],
                                                                    tuple[Any, str | None]]:
        """Read ``targets``: ReadPropertyMultiple in chunks, single reads where it is refused.

        A device that refuses a whole request for one bad object (some answer an unknown
        object with an error for the request, not for the property) does not take the other
        properties down: the chunk is read property by property, and the properties refused
        on their own are read alone for the next :data:`SPLIT_RETRY_READS` polls (then tried
        in the request again), so a poll does not pay the refusal each time."""
        app = self._require()
        out: dict[tuple[int, int, int], tuple[Any, str | None]] = {}
        for key, left in list(self._alone.items()):
            self._alone[key] = left - 1
            if left <= 0:
                del self._alone[key]
        alone = [t for t in targets if t.key in self._alone]
        targets = [t for t in targets if t.key not in self._alone]
        i = 0
        while i < len(targets) and self.read_multiple:
            chunk = targets[i:i + self._chunk]
            spec: list[Any] = []
            for t in chunk:
                spec += [t.objid, [t.prop]]
            what = f"read {len(chunk)} properties"
            try:
                res = await self._request(what, app.read_property_multiple(self.peer, spec))
            except ServiceRefused:
                log.info("device %r refuses ReadPropertyMultiple: single reads from now on",
                         self.device.id)
                self.read_multiple = False
                self._health.extra["read_multiple"] = 0
                break
            except TooLarge:
                if self._chunk == 1:
                    self.read_multiple = False
                    self._health.extra["read_multiple"] = 0
                    break
                self._chunk = max(1, self._chunk // 2)
                continue
            except PointRefused as exc:   # the whole request refused: each property alone
                for t in chunk:
                    out[t.key] = await self._read_one(t) if len(chunk) > 1 else (None, str(exc))
                    if len(chunk) > 1 and out[t.key][1] is not None:
                        self._alone[t.key] = SPLIT_RETRY_READS
                self._health.extra["read_alone"] = len(self._alone)
                i += len(chunk)
                continue
            if not isinstance(res, list):
                raise DeviceUnavailable(f"{what}: no valid answer ({type(res).__name__})")
            for objid, prop, _index, value in res:
                key = (int(objid[0]), int(objid[1]), int(prop))
                if isinstance(value, ErrorType):
                    out[key] = (None, f"BACnet error {value.errorClass}/{value.errorCode}")
                else:
                    out[key] = (value, None)
            for t in chunk:
                out.setdefault(t.key, (None, "not in the device's answer"))
            i += len(chunk)
        # single reads: the device refuses RPM (or it is off), and the properties read alone
        for t in [*targets[i:], *alone]:
            out[t.key] = await self._read_one(t)
        return out

    def _from_cov(self, point: Point, t: _Target) -> bool:
        obj = t.key[:2]
        return self.cov and point.kind in COV_KINDS and obj in self._subs and \
            obj in self._cov_values and obj not in self._read_from_device

    async def read_many(self, points: Sequence[Point]) -> dict[str, RawReading]:
        self._require()
        out: dict[str, RawReading] = {}
        targets: dict[str, _Target] = {}
        for p in points:
            try:
                targets[p.id] = self._target(p)
            except PointRefused as exc:
                out[p.id] = RawReading(None, error=str(exc))
        by_id = {p.id: p for p in points}
        wire = [t for pid, t in targets.items() if not self._from_cov(by_id[pid], t)]
        restart = _Target(self._device_objid, PropertyIdentifier("time-of-device-restart"))
        check_restart = self.cov and (self._restart_stamp is not None or not wire)
        got = await self._read_multiple(wire + ([restart] if check_restart else []))
        self._read_from_device.difference_update(t.key[:2] for t in wire)
        if check_restart:
            stamp, err = got.get(restart.key, (None, "no answer"))
            if err is None and self._restart_stamp is not None and stamp != self._restart_stamp:
                # a restarted device forgot its subscribers: subscribe again, read the values
                log.warning("device %r restarted: COV subscriptions made again", self.device.id)
                self.restarts_seen += 1
                self._subs.clear()   # the subscriber task makes them again
                self._cov_values.clear()
                got |= await self._read_multiple([t for t in targets.values() if t not in wire])
            if err is None:
                self._restart_stamp = stamp
        for p in points:
            t = targets.get(p.id)
            if t is None:
                continue
            if t.key in got:
                value, err = got[t.key]
                if err is not None:
                    out[p.id] = RawReading(None, error=f"point {p.id!r}: {err}")
                    continue
                number = raw_number(value)
                out[p.id] = RawReading(number) if number is not None else RawReading(
                    None, error=f"point {p.id!r}: {t.prop} is {value!r}, not a number")
            else:
                value = self._cov_values.get(t.key[:2])
                out[p.id] = RawReading(value) if value is not None else RawReading(
                    None, error=f"point {p.id!r}: no notification yet")
        if self.cov:
            for p in points:
                t = targets.get(p.id)
                if p.kind in COV_KINDS and t is not None and \
                        t.prop == PropertyIdentifier(PRESENT_VALUE):
                    self._cov_wanted.setdefault(t.key[:2], t)
            self._cov_health()
            if self._cov_task is None and self._app is not None:
                self._cov_task = asyncio.create_task(self._subscriber(self._app),
                                                     name=f"bacnet-cov-{self.device.id}")
        return out

    # --- COV -------------------------------------------------------------------------------------
    async def _subscriber(self, app: _GatewayApplication) -> None:
        """Make and renew the COV subscriptions of the points read, beside the reads (so that
        the first reads are not delayed by dozens of subscriptions), a few at a time. A device
        that does not answer is the reads' business; this task just tries again later."""
        while self._app is app and self.cov and not self._broken:
            now = time.monotonic()
            due = [t for obj, t in list(self._cov_wanted.items())
                   if obj not in self._cov_refused and
                   (obj not in self._subs or now >= self._subs[obj].renew_mono)]
            for i in range(0, len(due), SUBSCRIBE_AT_ONCE):
                if self._app is not app or not self.cov:
                    return
                results = await asyncio.gather(
                    *(self._subscribe(t) for t in due[i:i + SUBSCRIBE_AT_ONCE]),
                    return_exceptions=True)
                if any(isinstance(r, DriverError) for r in results):
                    break      # the device does not answer now: the reads will say so
                for r in results:
                    if isinstance(r, BaseException):   # never let this task die silently
                        log.warning("COV subscription failed: %r", r)
            if due:
                self._cov_health()
            await asyncio.sleep(COV_CHECK_S)

    def _cov_health(self) -> None:
        self._health.extra["cov_subscriptions"] = len(self._subs)
        self._health.extra["cov_pending"] = sum(
            1 for obj in self._cov_wanted if obj not in self._subs and obj not in self._cov_refused)

    async def _subscribe(self, t: _Target) -> None:
        app = self._require()
        lifetime = self.cfg.cov_lifetime_s
        try:
            await self._request(f"subscribe COV {t.objid[0]} {t.objid[1]}", app.request(
                SubscribeCOVRequest(subscriberProcessIdentifier=self._process_id,
                                    monitoredObjectIdentifier=t.objid,
                                    issueConfirmedNotifications=False, lifetime=lifetime,
                                    destination=self.peer)), breaks=False)
        except ServiceRefused:
            self.cov = False            # the device does not do COV after all: poll
            self._health.extra["cov"] = 0
            return
        except PointRefused:
            self._cov_refused.add(t.key[:2])   # this object has no COV: polled
            return
        self._subs[t.key[:2]] = _Subscription(t, time.monotonic() + lifetime / 2)

    def _on_cov(self, source: Address, process_id: int, objid: ObjectIdentifier,
                values: Any) -> None:
        """A COV notification: the present value into the cache (others are ignored)."""
        if source != self.peer or process_id != self._process_id:
            return
        obj = (int(objid[0]), int(objid[1]))
        if obj not in self._cov_wanted or obj in self._cov_refused:
            return
        try:
            object_class = get_vendor_info(ASHRAE_VENDOR).get_object_class(objid[0])
            for pv in values:
                if pv.propertyIdentifier != PropertyIdentifier(PRESENT_VALUE):
                    continue
                value = raw_number(pv.value.cast_out(
                    object_class.get_property_type(pv.propertyIdentifier)))
                if value is not None:
                    self._cov_values[obj] = value
                    self.notifications += 1
        except Exception:   # a notification the driver cannot decode: the point is polled
            log.warning("COV notification for %s not understood", objid, exc_info=True)
            self._subs.pop(obj, None)
            self._cov_refused.add(obj)

    # --- writes ----------------------------------------------------------------------------------
    async def write(self, point: Point, raw: float, priority: int | None = None) -> None:
        app = self._require()
        t = self._target(point)
        if not _address(point).writable:
            raise PointRefused(f"point {point.id!r}: a {_address(point).object_type} is "
                               f"read-only")
        prio = priority if priority is not None else point.write_priority
        # until the device's notification of the new value, the point is read from the device
        # (a read-back after this write must see the device's present value, not the last
        # notification)
        self._read_from_device.add(t.key[:2])
        await self._request(f"write {point.id} at priority {prio}", app.write_property(
            self.peer, t.objid, t.prop, bacnet_value(point, raw), priority=prio))

    async def release(self, point: Point, priority: int | None = None) -> None:
        """Relinquish: NULL at the point's priority."""
        app = self._require()
        t = self._target(point)
        prio = priority if priority is not None else point.write_priority
        self._read_from_device.add(t.key[:2])
        await self._request(f"relinquish {point.id} at priority {prio}", app.write_property(
            self.peer, t.objid, t.prop, Null(()), priority=prio))
