"""A mapping's BACnet/IP device served on loopback (bacpypes3): the virtual building's field
server and the point-table server of the driver tests.

:class:`BacnetObjects` is the device: one bacpypes3 application bound to the device's
``host:port`` (UDP, each device its own port, a /32 address so nothing is ever broadcast),
its device object (``bacnet.device_instance``, with a ``time-of-device-restart`` that changes
with every start) and one object per point of the mapping — an analog-input, -output or
-value, a binary-input, -output or -value or a multi-state-value as the point's address
says. Objects of the points a client writes (set-points, heartbeat, enable) are
*commandable*: a present value with a priority array and a relinquish default, so the EMS
writes at its priority (8 by default) and the site's own program at another (16, BACnet's
lowest), and a relinquish at 8 hands the point back to 16. Analog objects report changes of
value (COV increment 0); ReadPropertyMultiple and SubscribeCOV are served (either can be
switched off, as devices that lack them).

Faults: :meth:`BacnetObjects.stop` closes the socket (the port is closed: requests are lost,
UDP has no connection to refuse), :meth:`BacnetObjects.hang` keeps it bound and answers
nothing, a start after a stop is a restarted device (objects rebuilt from the stored values,
priority arrays empty, subscriptions forgotten).

:class:`BacnetPointServer` is its :class:`~services.twin.field.pointserver.FieldServer`, the
one point server the virtual building (plus ``command_local`` for the PLC's own program at
priority 16) and the driver tests use.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import Counter
from typing import Any

from bacpypes3.app import Application
from bacpypes3.basetypes import DateTime, EngineeringUnits, PriorityValue, TimeStamp
from bacpypes3.errors import PropertyError, UnrecognizedService
from bacpypes3.local.analog import (
    AnalogInputObject,
    AnalogOutputObject,
    AnalogValueObject,
    AnalogValueObjectCmd,
)
from bacpypes3.local.binary import (
    BinaryInputObject,
    BinaryOutputObject,
    BinaryValueObject,
)
from bacpypes3.local.cmd import Commandable
from bacpypes3.local.cov import GenericCriteria
from bacpypes3.local.device import DeviceObject
from bacpypes3.local.multistate import MultiStateValueObject
from bacpypes3.local.networkport import NetworkPortObject
from bacpypes3.primitivedata import Date, Null, TagClass, TagNumber, Time

from services.twin.field.pointserver import WRITE_KINDS, FieldServer, to_raw
from shared.fieldmap.mapping import (
    DEFAULT_BACNET_PRIORITY,
    BacnetAddress,
    Device,
    GatewayMapping,
    Point,
    PointKind,
    Protocol,
    raw_range,
)

log = logging.getLogger("resems.vbuilding")

LOCAL_PRIORITY = 16
"""The priority the site's own program (the PLC's local thermostat) commands at: BACnet's
lowest, so that any other writer — the EMS at 8 — overrides it while it writes."""
VENDOR_ID = 999   # BACpypes' vendor identifier (the virtual building has none registered)
_UNITS = {"degC": EngineeringUnits.degreesCelsius, "kW": EngineeringUnits.kilowatts,
          "kWh": EngineeringUnits.kilowattHours}


def _any_change(cls: type) -> type:
    """``cls`` reporting every change of its present value: bacpypes3's COV-increment criteria
    never report a NaN (no comparison with it holds) and multi-state objects have no increment
    for them at all; the devices here change their values once a step anyway."""
    return type(cls.__name__, (cls,), {"_cov_criteria": GenericCriteria})


class _MultiStateValueCmd(Commandable, MultiStateValueObject):
    """A commandable multi-state value (bacpypes3 ships the output, not the value)."""


class _BinaryValueCmd(Commandable, BinaryValueObject):
    """A commandable binary value on bacpypes3's *local* object, which keeps the property
    monitors COV needs (its ``BinaryValueObjectCmd`` builds on the plain one and fails a
    subscription)."""


_CLASSES: dict[str, tuple[type, type]] = {   # object type → (plain, commandable)
    name: (_any_change(plain), _any_change(cmd)) for name, (plain, cmd) in {
        "analog-input": (AnalogInputObject, AnalogInputObject),
        "analog-output": (AnalogOutputObject, AnalogOutputObject),
        "analog-value": (AnalogValueObject, AnalogValueObjectCmd),
        "binary-input": (BinaryInputObject, BinaryInputObject),
        "binary-output": (BinaryOutputObject, BinaryOutputObject),
        "binary-value": (BinaryValueObject, _BinaryValueCmd),
        "multi-state-value": (MultiStateValueObject, _MultiStateValueCmd)}.items()}


def _bacnet(point: Point, raw: float) -> Any:
    """A raw value as the object's present value."""
    kind = _addr(point).object_type.split("-")[0]
    if kind == "binary":
        return "active" if raw else "inactive"
    if kind == "multi":
        return max(1, round(raw))   # states count from 1
    return float(raw)


def _raw(value: Any) -> float:
    if isinstance(value, Null) or value is None:
        return 0.0
    return float(value)


def _addr(point: Point) -> BacnetAddress:
    a = point.address
    assert isinstance(a, BacnetAddress)
    return a


def _clip_raw(point: Point, raw: float) -> float:
    """A raw value the object can hold: finite, within the raw type (a device saturates)."""
    lo, hi = raw_range(point.address.type)
    return min(max(raw, lo), hi) if math.isfinite(raw) else raw


class BacnetObjects:
    """One BACnet/IP device of a mapping on loopback (see the module docs)."""

    def __init__(self, mapping: GatewayMapping, device: Device, host: str = "127.0.0.1", *,
                 read_multiple: bool = True, cov: bool = True) -> None:
        if device.protocol is not Protocol.bacnet_ip or device.bacnet is None:
            raise ValueError(f"device {device.id!r} is not a BACnet/IP device")
        self.device, self.host, self.port = device, host, device.port
        self.points = {p.id: p for p in mapping.points_of(device.id)}
        self.raw: dict[str, float] = {pid: 0.0 for pid in self.points}
        self.read_multiple, self.cov = read_multiple, cov
        self.app: Application | None = None
        self.objects: dict[str, Any] = {}
        self.hung = False
        self.starts = 0
        self._last_start_s = 0.0
        # present-value commands (and relinquishes: NULL) received, per priority
        self.writes_by_priority: Counter[int] = Counter()
        self.relinquished_by_priority: Counter[int] = Counter()
        self._by_objid = {(_addr(p).object_type, _addr(p).instance): p
                          for p in self.points.values()}

    @property
    def running(self) -> bool:
        return self.app is not None

    # --- the application ------------------------------------------------------------------------
    def _object(self, p: Point) -> Any:
        a = _addr(p)
        plain, commandable = _CLASSES[a.object_type]
        cmd = p.kind in WRITE_KINDS
        cls = commandable if cmd else plain
        value = _bacnet(p, self.raw[p.id])
        kw: dict[str, Any] = {"objectIdentifier": (a.object_type, a.instance),
                              "objectName": p.id, "presentValue": value,
                              "statusFlags": [0, 0, 0, 0], "eventState": "normal",
                              "outOfService": False}
        kind = a.object_type.split("-")[0]
        if kind == "analog":
            kw["covIncrement"] = 0.0
            if p.unit in _UNITS:
                kw["units"] = _UNITS[p.unit]
        if kind == "multi":
            kw["numberOfStates"] = int(min(raw_range(a.type)[1], 2**16 - 1))
        if issubclass(cls, Commandable):
            kw["relinquishDefault"] = value
        obj = cls(**kw)
        if issubclass(cls, Commandable):
            # the stored value is the relinquish default, not a command at 16 (which the
            # presentValue keyword would be)
            obj.priorityArray[LOCAL_PRIORITY - 1] = PriorityValue(null=())
        return obj

    def _restart_stamp(self) -> TimeStamp:
        # a restart in the same hundredth of a second as the last still gets its own time
        when = max(time.time(), self._last_start_s + 0.01)
        self._last_start_s = when
        return TimeStamp(dateTime=DateTime(date=Date.now(when), time=Time.now(when)))

    def _application(self) -> Application:
        cfg = self.device.bacnet
        assert cfg is not None
        device_object = DeviceObject(objectIdentifier=("device", cfg.device_instance),
                                     objectName=f"resems-{self.device.id}",
                                     vendorIdentifier=VENDOR_ID,
                                     timeOfDeviceRestart=self._restart_stamp())
        # a /32 address: its broadcast address is itself, so the stack never broadcasts
        port_object = NetworkPortObject(f"{self.host}/32:{self.port}",
                                        objectIdentifier=("network-port", 1),
                                        objectName="NetworkPort-1", networkNumber=0,
                                        networkNumberQuality="unknown")
        objects = {pid: self._object(p) for pid, p in self.points.items()}
        served = self

        class _Device(Application):
            def get_services_supported(self) -> Any:
                services = super().get_services_supported()
                if not served.read_multiple:
                    services[services.readPropertyMultiple] = 0
                if not served.cov:
                    services[services.subscribeCOV] = 0
                return services

            async def do_ReadPropertyMultipleRequest(self, apdu: Any) -> None:
                if not served.read_multiple:   # a device without the service rejects it
                    raise UnrecognizedService()
                await super().do_ReadPropertyMultipleRequest(apdu)

            async def do_WritePropertyRequest(self, apdu: Any) -> None:
                p = served._by_objid.get((str(apdu.objectIdentifier[0]),
                                          int(apdu.objectIdentifier[1])))
                if p is not None and str(apdu.propertyIdentifier) == _addr(p).prop:
                    if p.kind not in WRITE_KINDS:   # what the site reports is not written
                        raise PropertyError("writeAccessDenied")
                    tags = [t for t in apdu.propertyValue.tagList   # inside its context tags
                            if t.tag_class not in (TagClass.opening, TagClass.closing)]
                    null = len(tags) == 1 and tags[0].tag_class == TagClass.application and \
                        tags[0].tag_number == TagNumber.null
                    counter = served.relinquished_by_priority if null else \
                        served.writes_by_priority
                    counter[int(apdu.priority or LOCAL_PRIORITY)] += 1
                await super().do_WritePropertyRequest(apdu)

            async def do_SubscribeCOVRequest(self, apdu: Any) -> None:
                if not served.cov:
                    raise UnrecognizedService()
                await super().do_SubscribeCOVRequest(apdu)

        app = _Device.from_object_list([device_object, port_object, *objects.values()])
        for link in app.link_layers.values():
            self._gate(link.server)
        self.objects = objects
        return app

    def _gate(self, udp: Any) -> None:
        """A hung device: datagrams in and out are dropped while :attr:`hung` is set; and
        nothing is sent once the socket is closed (bacpypes3 sends its notifications from
        tasks that may run after the close, and asyncio fails on a closed transport)."""
        incoming, outgoing = udp.confirmation, udp.indication

        async def confirmation(pdu: Any) -> None:
            if not self.hung:
                await incoming(pdu)

        async def indication(pdu: Any) -> None:
            transport = getattr(udp, "local_transport", None)
            if not self.hung and not (transport is not None and transport.is_closing()):
                await outgoing(pdu)

        udp.confirmation, udp.indication = confirmation, indication

    async def start(self) -> None:
        """Serve (again: a restarted device — new objects from the stored values)."""
        self.hung = False
        if self.app is not None:
            return
        self.app = self._application()
        self.starts += 1
        await _bound(self.app)

    async def stop(self) -> None:
        """The device is gone: its socket closed (values kept in :attr:`raw`)."""
        self.hung = False
        if self.app is None:
            return
        for pid in self.points:
            self.raw[pid] = self.get_raw(pid)
        with contextlib.suppress(Exception):
            self.app.close()
        self.app = None
        self.objects = {}
        await asyncio.sleep(0)   # the transport closes its socket on the loop's next turn

    async def hang(self) -> None:
        """The device hangs: its port stays bound and nothing is answered."""
        if self.app is None:
            await self.start()
        self.hung = True

    # --- values ---------------------------------------------------------------------------------
    def set_raw(self, point_id: str, raw: float, priority: int | None = None) -> None:
        """Set a point's raw value: an object's own value, or for a commandable object the
        command at ``priority`` (default: its relinquish default, the device's own value)."""
        p = self.points[point_id]
        raw = _clip_raw(p, raw)
        self.raw[point_id] = raw
        obj = self.objects.get(point_id)
        if obj is None:
            return
        value = _bacnet(p, raw) if math.isfinite(raw) else raw
        if isinstance(obj, Commandable):
            if priority is None:
                obj.relinquishDefault = value
                obj.recalculating()
            else:   # typed as the present value, as a client's write would be
                value_type = obj._elements["presentValue"]
                obj.priorityArray[priority - 1] = PriorityValue(value_type(value_type.cast(value)))
        else:
            obj.presentValue = value

    def relinquish(self, point_id: str, priority: int) -> None:
        obj = self.objects.get(point_id)
        if isinstance(obj, Commandable):
            obj.priorityArray[priority - 1] = PriorityValue(null=())

    def get_raw(self, point_id: str) -> float:
        """A point's raw present value (what a client reads)."""
        obj = self.objects.get(point_id)
        if obj is None:
            return self.raw[point_id]
        return _raw(obj.presentValue)

    def priority_array(self, point_id: str) -> list[float | None]:
        """The 16 slots of a commandable object's priority array (raw; None: relinquished)."""
        obj = self.objects[point_id]
        out: list[float | None] = []
        for pv in obj.priorityArray:
            out.append(None if pv.null is not None else _raw(getattr(pv, pv._choice)))
        return out

    def commanded_at(self) -> dict[str, int | None]:
        """Per commandable point the priority in control (None: the relinquish default)."""
        out: dict[str, int | None] = {}
        for pid, obj in self.objects.items():
            if isinstance(obj, Commandable):
                slots = self.priority_array(pid)
                out[pid] = next((i + 1 for i, v in enumerate(slots) if v is not None), None)
        return out

    def state(self) -> dict[str, Any]:
        """What the control API shows of the device: writes per priority, who commands what."""
        at = self.commanded_at()
        return {"writes_by_priority": {str(k): v for k, v in
                                       sorted(self.writes_by_priority.items())},
                "relinquished_by_priority": {str(k): v for k, v in
                                             sorted(self.relinquished_by_priority.items())},
                "commanded_at": {str(k): sum(1 for v in at.values() if v == k)
                                 for k in sorted({v for v in at.values() if v is not None})},
                "relinquished": sum(1 for v in at.values() if v is None),
                "starts": self.starts}


async def _bound(app: Application) -> None:
    """Until the application's socket is bound (bacpypes3 binds in a task)."""
    for link in app.link_layers.values():
        tasks = list(getattr(link.server, "_transport_tasks", []))
        if tasks:
            await asyncio.wait_for(asyncio.gather(*tasks), 5.0)


class UdpHangServer:
    """A UDP port that takes datagrams and never answers (a hung BACnet device's stack)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._transport: asyncio.BaseTransport | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        # reuse_port as bacpypes3 binds its sockets, so the port is taken even while the
        # device's own socket is still closing
        self._transport, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, local_addr=(self.host, self.port), reuse_port=True)

    async def stop(self) -> None:
        if self._transport is not None:
            self._transport.close()
            await asyncio.sleep(0)   # closed on the loop's next turn
        self._transport = None


# --- the point server --------------------------------------------------------------------------
class BacnetPointServer(FieldServer):
    """A mapping's BACnet/IP device as a :class:`~services.twin.field.pointserver.FieldServer`:
    :meth:`set` (and the plant's ``publish``) is the device's own value (a commandable
    object's relinquish default), what a client writes at a priority overrides it;
    :meth:`command_local` is the site's own program at :data:`LOCAL_PRIORITY`; :meth:`hang`
    keeps the port bound, silent."""

    def __init__(self, mapping: GatewayMapping, device_id: str, *, read_multiple: bool = True,
                 cov: bool = True, **kw: Any) -> None:
        super().__init__(mapping, device_id, **kw)
        self.bacnet = BacnetObjects(mapping, self.device, self.host,
                                    read_multiple=read_multiple, cov=cov)

    async def _push(self, point_id: str) -> None:
        self.bacnet.set_raw(point_id, self.raw[point_id])

    def _pull(self, point_id: str) -> None:
        if self.bacnet.running:
            self.raw[point_id] = self.bacnet.get_raw(point_id)

    async def zero(self) -> None:
        await super().zero()
        # a restarted device: what clients commanded is gone too
        for pid, p in self.points.items():
            if p.kind in WRITE_KINDS and self.bacnet.running:
                for prio in range(1, 17):
                    self.bacnet.relinquish(pid, prio)

    async def hang(self) -> None:
        if not self.running:
            await self.start()
        await self.bacnet.hang()

    async def start(self, *, zeros: bool = False) -> None:
        self.bacnet.hung = False
        await super().start(zeros=zeros)

    async def _serve(self) -> None:
        self.bacnet.raw = dict(self.raw)
        await self.bacnet.start()

    async def _unserve(self) -> None:
        await self.bacnet.stop()
        self.raw.update(self.bacnet.raw)

    def priority_array(self, point_id: str) -> list[float | None]:
        return self.bacnet.priority_array(point_id)

    async def command_local(self, setpoints: dict[str, float]) -> None:
        """The PLC's own program commands the set-points at :data:`LOCAL_PRIORITY`: what
        they fall back to when the EMS relinquishes its priority."""
        for pid, p in self.points.items():
            if p.kind is PointKind.setpoint and pid in setpoints:
                self.bacnet.set_raw(pid, to_raw(p, setpoints[pid]), LOCAL_PRIORITY)

    def field_state(self) -> dict[str, Any]:
        """What the virtual building's control API shows of the device."""
        return self.bacnet.state()


__all__ = ["DEFAULT_BACNET_PRIORITY", "LOCAL_PRIORITY", "BacnetObjects", "BacnetPointServer",
           "UdpHangServer"]
