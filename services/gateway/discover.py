"""Discovery that drafts a mapping (issue 29 item 3): ``ems gateway discover bacnet|opcua|modbus``.

Each discovery asks the field what it has and drafts a mapping file
(:mod:`shared.fieldmap.draft`) with the points it could match to the gateway API by name:

* **BACnet/IP** (bacpypes3): Who-Is (broadcast on ``--network``, or directed at one
  ``--address``), then each answering device's object list, and per object its name, present
  value and engineering units. An object whose name is an API point's becomes that point
  (analog objects REAL → float32, binary → bool, multi-state → uint16; the gateway's counters
  as uint16), its units converted to the API's.
* **OPC UA** (asyncua): the address space browsed from the Objects folder (hierarchical
  references, bounded depth and node count): every variable with its node id, browse and
  display name, data type, access level, value and ``EngineeringUnits`` where it has them. A
  variable whose browse or display name is an API point's becomes that point.
* **Modbus TCP** (pymodbus): a scan of the given register ranges per table. Modbus has no
  names: the draft maps nothing and lists what answers, with raw values and their int16 and
  float32 readings, for the engineer to name.

Everything is bounded: every request by ``timeout_s`` (and the whole discovery by the
caller's bound), and the browse/scan sizes. Progress goes to a callback (stderr in the CLI).
Failures raise :class:`DiscoveryError` with one line.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from shared.building import Building
from shared.fieldmap.draft import ApiPoints, api_unit, scale_offset
from shared.fieldmap.mapping import DEFAULT_BACNET_PRIORITY, PointKind

Progress = Callable[[str], None]
MAX_OPCUA_NODES = 5000
MAX_OPCUA_DEPTH = 10
MAX_SCAN = 10_000   # registers per table a Modbus scan reads at most


class DiscoveryError(Exception):
    """Discovery could not run or found nothing (one line for the operator)."""


class _Refused(Exception):
    """A device refused one request (BACnet error, reject or abort)."""


def _quiet(_: str) -> None:
    return None


def _ident(text: str, fallback: str) -> str:
    """A device id as the mapping takes it (letters, digits, ``_.-``)."""
    out = re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")[:120]
    return out or fallback


@dataclass
class Discovery:
    """What a discovery found: the draft's devices and matched points, the rest."""

    source: str
    devices: list[dict[str, Any]] = field(default_factory=list)
    points: list[dict[str, Any]] = field(default_factory=list)
    found: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    unitless: list[str] = field(default_factory=list)   # API points the device gave no unit

    def all_notes(self) -> list[str]:
        if not self.unitless:
            return self.notes
        return [*self.notes, f"{len(self.unitless)} point(s) without a unit on the device: "
                f"the API's unit assumed (scale 1): {', '.join(self.unitless)}"]


def _point(api: ApiPoints, pid: str, device: str, address: dict[str, Any], device_unit: str | None,
           discovery: Discovery, *, writable: bool) -> dict[str, Any] | None:
    """The draft entry of API point ``pid``, or None (noted) when the device's object cannot be
    it (a written point on a read-only object)."""
    kind = api.kind[pid]
    if kind in (PointKind.setpoint, PointKind.heartbeat, PointKind.enable) and not writable:
        discovery.notes.append(f"{pid}: found at {address}, but it is read-only and the "
                               f"gateway writes a {kind.value}")
        return None
    entry: dict[str, Any] = {"id": pid, "device": device, "kind": kind.value}
    unit = api_unit(pid)
    if unit:
        entry["unit"] = unit
        conv = scale_offset(device_unit, unit)
        if conv is None:
            if device_unit:
                discovery.notes.append(f"{pid}: the device's unit {device_unit!r} is not "
                                       f"known as {unit}: scale 1 assumed, check it")
            else:
                discovery.unitless.append(pid)
        else:
            scale, offset = conv
            if scale != 1.0:
                entry["scale"] = scale
            if offset != 0.0:
                entry["offset"] = offset
    entry["address"] = address
    return entry


def _setpoint_rules(points: list[dict[str, Any]], api: ApiPoints, *, relinquish: bool) -> None:
    """Limits (the plant's bounds) and a proposed fallback on the set-points of a draft."""
    has_enable = any(p["kind"] == PointKind.enable.value for p in points)
    for p in points:
        if p["kind"] != PointKind.setpoint.value:
            continue
        lo, hi = api.setpoints[p["id"]]
        p["limits"] = [lo, hi]
        if relinquish:
            p["fallback"] = "release"
        elif has_enable:
            p["fallback"] = "clear_enable"
        else:
            p |= {"fallback": "safe_value", "safe_value": 0.0}


# --- BACnet/IP ----------------------------------------------------------------------------------
_BACNET_MAPPABLE = ("analog-input", "analog-output", "analog-value", "binary-input",
                    "binary-output", "binary-value", "multi-state-value")


def _bacnet_type(object_type: str, kind: PointKind) -> str:
    family = object_type.split("-")[0]
    if family == "binary":
        return "bool"
    if family == "multi":
        return "uint16"
    if kind in (PointKind.heartbeat, PointKind.alive_counter, PointKind.enable):
        return "uint16"   # a counter (or a flag) on a REAL: an integer the REAL holds exactly
    return "float32"


def _plain(value: Any) -> Any:
    """A bacpypes3 value as YAML takes it."""
    if value is None:
        return None
    if isinstance(value, bool | int | float):
        return float(value) if isinstance(value, float) else value
    if isinstance(value, str):
        return str(value)
    try:
        return float(value)
    except (TypeError, ValueError):
        return str(value)


async def discover_bacnet(building: Building, *, address: str | None = None,
                          network: str | None = None, device_instance: int | None = None,
                          local_port: int | None = None, local_device_instance: int = 4194301,
                          timeout_s: float = 1.0, who_is_s: float = 3.0,
                          progress: Progress = _quiet) -> Discovery:
    """Who-Is / I-Am, then each device's objects (see the module docs).

    ``address``: one device's ``host:port`` (a directed Who-Is); ``network``: the local
    interface ``ADDR/MASK`` a broadcast Who-Is goes out on (default ``127.0.0.1/32``).
    """
    from bacpypes3.apdu import ErrorRejectAbortNack
    from bacpypes3.app import Application
    from bacpypes3.local.device import DeviceObject
    from bacpypes3.local.networkport import NetworkPortObject
    from bacpypes3.pdu import Address
    from bacpypes3.primitivedata import ObjectIdentifier

    from services.gateway.drivers.bacnet import VENDOR_ID

    for name in ("bacpypes3",):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    local = network or "127.0.0.1/32"
    if "/" not in local:
        raise DiscoveryError(f"--network {local!r}: give the local interface as ADDR/MASK, "
                             f"e.g. 192.168.1.20/24")
    port = local_port if local_port is not None else (0 if address else 47808)
    source = "ems gateway discover bacnet" + (f" --address {address}" if address else "") + \
        (f" --network {network}" if network else "")
    result = Discovery(source=source)
    api = ApiPoints(building)
    try:
        device_object = DeviceObject(objectIdentifier=("device", local_device_instance),
                                     objectName="resems-discover", vendorIdentifier=VENDOR_ID,
                                     apduTimeout=max(1, round(timeout_s * 1000)),
                                     numberOfApduRetries=0)
        port_object = NetworkPortObject(f"{local}:{port}", objectIdentifier=("network-port", 1),
                                        objectName="NetworkPort-1", networkNumber=0,
                                        networkNumberQuality="unknown")
        app = Application.from_object_list([device_object, port_object])
    except (ValueError, TypeError, RuntimeError, OSError) as exc:
        raise DiscoveryError(f"BACnet stack on {local}:{port}: {exc}") from None

    async def read(addr: Any, objid: Any, prop: str, index: int | None = None) -> Any:
        try:
            async with asyncio.timeout(timeout_s + 0.5):
                return await app.read_property(addr, objid, prop, index)
        except ErrorRejectAbortNack as exc:   # a BaseException in bacpypes3: made an error
            raise _Refused(f"{prop}: {exc}") from None

    async def object_list(addr: Any, objid: Any) -> list[Any]:
        """The device's object list: whole, or (a device that cannot send it in one APDU
        without segmentation) element by element after its length."""
        try:
            return list(await read(addr, objid, "object-list"))
        except _Refused:
            n = int(await read(addr, objid, "object-list", 0))
            if not 0 <= n <= 100_000:
                raise _Refused(f"object-list: a length of {n}") from None
            return [await read(addr, objid, "object-list", i) for i in range(1, n + 1)]

    try:
        await asyncio.sleep(0)   # the socket binds in a task
        low = high = device_instance
        target = Address(address) if address else None
        progress(f"Who-Is {'to ' + address if address else 'broadcast on ' + local}"
                 + (f" for device {device_instance}" if device_instance is not None else "")
                 + f", waiting {who_is_s:g} s for I-Am")
        async with asyncio.timeout(who_is_s + 2.0):
            i_ams = await app.who_is(low, high, address=target, timeout=who_is_s)
        if not i_ams:
            raise DiscoveryError("no device answered Who-Is" +
                                 (f" at {address}" if address else f" on {local}"))
        for i_am in i_ams:
            inst = int(i_am.iAmDeviceIdentifier[1])
            if getattr(i_am.pduSource, "addrTuple", None) is None:
                # behind a BACnet router (a remote station): the draft cannot name its route
                result.notes.append(f"device {inst} answered from {i_am.pduSource}, behind a "
                                    f"router: map it with bacnet.network and bacnet.router")
                continue
            host, dport = i_am.pduSource.addrTuple
            progress(f"device {inst} at {host}:{dport}: reading its object list")
            dev_objid = ObjectIdentifier(("device", inst))
            try:
                name = str(await read(i_am.pduSource, dev_objid, "object-name"))
                objects = await object_list(i_am.pduSource, dev_objid)
            except (TimeoutError, Exception) as exc:   # bacpypes3 errors are many
                raise DiscoveryError(f"device {inst} at {host}:{dport}: reading its object "
                                     f"list failed: {type(exc).__name__}: {exc}") from None
            dev_id = _ident(name, f"bacnet_{inst}")
            if any(d["id"] == dev_id for d in result.devices):   # two devices of one name
                dev_id = f"{dev_id}_{inst}"
            dev: dict[str, Any] = {"id": dev_id, "protocol": "bacnet_ip", "host": host,
                                   "port": int(dport), "timeout_s": 1.0, "retries": 1,
                                   "bacnet": {"device_instance": inst}}
            if not host.startswith("127."):   # the gateway's own address on that network
                dev["bacnet"]["local_address"] = f"{local.split('/')[0]}:{port}"
            result.devices.append(dev)
            progress(f"device {inst} {name!r}: {len(objects)} objects")
            for objid in objects:
                otype, oinst = str(objid[0]), int(objid[1])
                if otype in ("device", "network-port"):
                    continue
                try:
                    oname = str(await read(i_am.pduSource, objid, "object-name"))
                except Exception as exc:
                    result.found.append({"device": dev_id, "object": f"{otype},{oinst}",
                                         "error": f"{type(exc).__name__}: {exc}"[:200]})
                    continue
                value: Any = None
                units: str | None = None
                with contextlib.suppress(Exception):
                    value = _plain(await read(i_am.pduSource, objid, "present-value"))
                if otype.startswith("analog"):
                    with contextlib.suppress(Exception):
                        u = await read(i_am.pduSource, objid, "units")
                        units = None if u is None else str(u)
                pid = api.match(oname) if otype in _BACNET_MAPPABLE else None
                entry = None
                if pid is not None and any(p["id"] == pid for p in result.points):
                    result.notes.append(f"{pid}: also found as {otype} {oinst} on {dev_id} "
                                        f"(the first one is mapped)")
                elif pid is not None:
                    kind = api.kind[pid]
                    addr = {"object_type": otype, "instance": oinst,
                            "type": _bacnet_type(otype, kind)}
                    entry = _point(api, pid, dev_id, addr, units, result,
                                   writable=not otype.endswith("-input"))
                    if entry is not None and kind in (PointKind.setpoint, PointKind.heartbeat,
                                                      PointKind.enable):
                        entry["priority"] = DEFAULT_BACNET_PRIORITY
                if entry is not None:
                    result.points.append(entry)
                    continue
                found: dict[str, Any] = {"device": dev_id, "object_type": otype,
                                         "instance": oinst, "name": oname, "value": value}
                if units:
                    found["units"] = units
                result.found.append(found)
    finally:
        with contextlib.suppress(Exception):
            app.close()
        await asyncio.sleep(0)
    _setpoint_rules(result.points, api, relinquish=True)
    return result


# --- OPC UA ---------------------------------------------------------------------------------------
#: OPC UA's built-in data types (namespace 0 numeric ids) → the mapping's raw type
_OPCUA_TYPES = {1: "bool", 2: "int16", 3: "uint16", 4: "int16", 5: "uint16", 6: "int32",
                7: "uint32", 8: "int64", 9: "uint64", 10: "float32", 11: "float64"}


async def discover_opcua(building: Building, endpoint: str, *, timeout_s: float = 2.0,
                         progress: Progress = _quiet, max_nodes: int = MAX_OPCUA_NODES,
                         max_depth: int = MAX_OPCUA_DEPTH,
                         security: dict[str, Any] | None = None) -> Discovery:
    """Browse an OPC UA server's address space from the Objects folder.

    ``security``: the device settings of the mapping for message security
    (``security_mode`` sign / sign_and_encrypt, ``security_policy``, ``certificate``,
    ``private_key``, ``server_certificate``); they go into the draft's device as given."""
    from urllib.parse import urlparse

    from asyncua import Client, ua

    for name in ("asyncua", "asyncua.client", "asyncua.common", "asyncua.uaprotocol"):
        logging.getLogger(name).setLevel(logging.CRITICAL)
    url = urlparse(endpoint)
    if url.scheme != "opc.tcp" or not url.hostname:
        raise DiscoveryError(f"{endpoint!r} is not an OPC UA endpoint opc.tcp://host:port/…")
    host, port = url.hostname, url.port or 4840
    result = Discovery(source=f"ems gateway discover opcua {endpoint}")
    api = ApiPoints(building)
    dev_id = _ident(f"opcua_{host}_{port}", "opcua")
    sec = {k: v for k, v in (security or {}).items() if v is not None}
    result.devices.append({"id": dev_id, "protocol": "opcua", "host": host, "port": port,
                           "endpoint": endpoint, "timeout_s": 1.0, "retries": 1, **sec})
    client = Client(endpoint, timeout=timeout_s)
    mode = sec.get("security_mode", "none")
    progress(f"connecting to {endpoint} (security {mode})")
    try:
        if mode != "none":
            from asyncua.crypto import security_policies

            policy = getattr(security_policies,
                             f"SecurityPolicy{sec.get('security_policy', 'Basic256Sha256')}")
            await client.set_security(
                policy, str(sec["certificate"]), str(sec["private_key"]),
                server_certificate=None if sec.get("server_certificate") is None
                else str(sec["server_certificate"]),
                mode=ua.MessageSecurityMode.Sign if mode == "sign"
                else ua.MessageSecurityMode.SignAndEncrypt)
        async with asyncio.timeout(timeout_s * 2 + 1):
            await client.connect()
    except (TimeoutError, OSError, ua.UaError, Exception) as exc:
        with contextlib.suppress(Exception):
            client.disconnect_socket()
        raise DiscoveryError(f"{endpoint}: cannot connect: {type(exc).__name__}: {exc}") from None

    async def bounded(aw: Any) -> Any:
        async with asyncio.timeout(timeout_s + 0.5):
            return await aw

    seen: set[str] = set()
    variables: list[dict[str, Any]] = []
    try:
        server_node = client.get_node(ua.ObjectIds.Server).nodeid
        queue: list[tuple[Any, int]] = [(client.nodes.objects, 0)]
        while queue and len(seen) < max_nodes:
            node, depth = queue.pop(0)
            children = await bounded(node.get_children(refs=ua.ObjectIds.HierarchicalReferences))
            for child in children:
                key = child.nodeid.to_string()
                if key in seen or child.nodeid == server_node:
                    continue
                seen.add(key)
                cls = await bounded(child.read_node_class())
                if cls == ua.NodeClass.Variable:
                    variables.append(await _opcua_variable(child, bounded, ua))
                elif cls == ua.NodeClass.Object and depth + 1 < max_depth:
                    queue.append((child, depth + 1))
        progress(f"{endpoint}: {len(variables)} variables in {len(seen)} nodes")
    except TimeoutError:
        raise DiscoveryError(f"{endpoint}: no answer within {timeout_s + 0.5:g} s while "
                             f"browsing") from None
    except (OSError, ua.UaError) as exc:
        raise DiscoveryError(f"{endpoint}: browsing failed: {type(exc).__name__}: {exc}") from None
    finally:
        try:
            async with asyncio.timeout(1.0):
                await client.disconnect()
        except Exception:
            with contextlib.suppress(Exception):
                client.disconnect_socket()
    for var in variables:
        pid = api.match(var["browse_name"]) or api.match(var["display_name"])
        if pid is not None and var["type"] is not None and \
                not any(p["id"] == pid for p in result.points):
            entry = _point(api, pid, dev_id, {"node_id": var["node_id"], "type": var["type"]},
                           var.get("units"), result, writable=var["writable"])
            if entry is not None:
                result.points.append(entry)
                continue
        result.found.append({k: v for k, v in var.items() if v is not None})
    _setpoint_rules(result.points, api, relinquish=False)
    return result


async def _opcua_variable(node: Any, bounded: Callable[[Any], Any], ua: Any) -> dict[str, Any]:
    bname = await bounded(node.read_browse_name())
    dname = await bounded(node.read_display_name())
    dtype = await bounded(node.read_data_type())
    access = await bounded(node.read_attribute(ua.AttributeIds.AccessLevel))
    level = int(access.Value.Value or 0) if access.Value is not None else 0
    raw_type = _OPCUA_TYPES.get(dtype.Identifier) if dtype.NamespaceIndex == 0 else None
    value: Any = None
    with contextlib.suppress(Exception):
        v = await bounded(node.read_value())
        value = v if isinstance(v, bool | int | float | str) else str(v)
    units: str | None = None
    with contextlib.suppress(Exception):
        prop = await bounded(node.get_child("0:EngineeringUnits"))
        eu = await bounded(prop.read_value())
        units = (eu.DisplayName.Text if eu.DisplayName and eu.DisplayName.Text else None) or \
            _unece(eu.UnitId)
    return {"node_id": node.nodeid.to_string(), "browse_name": bname.Name,
            "display_name": dname.Text or bname.Name, "type": raw_type,
            "writable": bool(level & ua.AccessLevel.CurrentWrite.mask),
            "value": value, "units": units}


def _unece(unit_id: int | None) -> str | None:
    """An OPC UA ``EUInformation.UnitId`` (UNECE Rec. 20 code as a number) as its code."""
    if not unit_id or unit_id < 0:
        return None
    chars = []
    for shift in (16, 8, 0):
        c = (unit_id >> shift) & 0xFF
        if c:
            chars.append(chr(c))
    return "".join(chars) or None


# --- Modbus TCP -----------------------------------------------------------------------------------
def parse_range(text: str, what: str) -> range:
    """``0-99`` (or ``12``) as a range of registers, else :class:`ValueError`."""
    m = re.fullmatch(r"\s*(\d{1,5})\s*(?:-\s*(\d{1,5}))?\s*", text)
    if not m:
        raise ValueError(f"{what} {text!r} is not a register range FIRST-LAST, e.g. 0-99")
    lo = int(m.group(1))
    hi = int(m.group(2)) if m.group(2) is not None else lo
    if not lo <= hi <= 65535:
        raise ValueError(f"{what} {text!r}: FIRST ≤ LAST ≤ 65535")
    if hi - lo + 1 > MAX_SCAN:
        raise ValueError(f"{what} {text!r}: at most {MAX_SCAN} registers per scan")
    return range(lo, hi + 1)


def _readings(regs: dict[int, int], r: int) -> dict[str, Any]:
    raw = regs[r]
    out: dict[str, Any] = {"raw": raw, "int16": struct.unpack(">h", struct.pack(">H", raw))[0]}
    if r + 1 in regs:
        f = struct.unpack(">f", struct.pack(">HH", raw, regs[r + 1]))[0]
        if math.isfinite(f) and (f == 0.0 or 1e-6 <= abs(f) <= 1e9):
            out["float32"] = float(f"{f:.7g}")
    return out


async def discover_modbus(building: Building, host: str, port: int = 502, *, unit_id: int = 1,
                          ranges: dict[str, range], timeout_s: float = 1.0,
                          block: int = 100, progress: Progress = _quiet) -> Discovery:
    """Scan register ranges per table (``input``, ``holding``, ``coil``, ``discrete``): what
    answers and its raw value. A block the device refuses (Modbus exception) is read register
    by register, so the edges of what it serves are found exactly."""
    from pymodbus.client import AsyncModbusTcpClient
    from pymodbus.exceptions import ModbusException

    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    result = Discovery(source=f"ems gateway discover modbus {host}:{port} --device-id {unit_id} "
                              + " ".join(f"--{t} {r.start}-{r.stop - 1}"
                                         for t, r in ranges.items()))
    dev_id = _ident(f"modbus_{host}_{port}_{unit_id}", "modbus")
    result.devices.append({"id": dev_id, "protocol": "modbus_tcp", "host": host, "port": port,
                           "unit_id": unit_id, "timeout_s": 1.0, "retries": 1,
                           "byte_order": "big", "word_order": "big"})
    client = AsyncModbusTcpClient(host, port=port, timeout=timeout_s, retries=0,
                                  reconnect_delay=0, name="discover")
    progress(f"connecting to {host}:{port} (unit {unit_id})")
    try:
        async with asyncio.timeout(timeout_s + 1):
            ok = await client.connect()
    except (TimeoutError, OSError) as exc:
        client.close()
        raise DiscoveryError(f"{host}:{port}: cannot connect: {type(exc).__name__}") from None
    if not ok:
        client.close()
        raise DiscoveryError(f"{host}:{port}: connection refused or no answer")
    readers = {"input": client.read_input_registers, "holding": client.read_holding_registers,
               "coil": client.read_coils, "discrete": client.read_discrete_inputs}

    async def read(table: str, start: int, count: int) -> list[int] | None:
        try:
            async with asyncio.timeout(timeout_s + 0.5):
                rr = await readers[table](start, count=count, device_id=unit_id)
        except (TimeoutError, ModbusException) as exc:
            raise DiscoveryError(f"{host}:{port} unit {unit_id}: no answer reading {table} "
                                 f"{start}+{count} within {timeout_s:g} s "
                                 f"({type(exc).__name__})") from None
        if rr.isError():
            return None
        if table in ("coil", "discrete"):
            return [1 if b else 0 for b in rr.bits[:count]]
        return list(rr.registers)

    try:
        for table, rng in ranges.items():
            answered: dict[int, int] = {}
            size = block if table in ("input", "holding") else 8 * block
            for start in range(rng.start, rng.stop, size):
                count = min(size, rng.stop - start)
                values = await read(table, start, count)
                if values is None:   # refused as a block: one by one
                    for r in range(start, start + count):
                        one = await read(table, r, 1)
                        if one is not None:
                            answered[r] = one[0]
                else:
                    answered.update(zip(range(start, start + count), values, strict=False))
            progress(f"{table} {rng.start}-{rng.stop - 1}: {len(answered)} answered")
            for r in sorted(answered):
                entry: dict[str, Any] = {"table": table, "register": r}
                if table in ("coil", "discrete"):
                    entry["raw"] = answered[r]
                else:
                    entry |= _readings(answered, r)
                result.found.append(entry)
    finally:
        client.close()
    if not result.found:
        raise DiscoveryError(f"{host}:{port} unit {unit_id}: no register in the given ranges "
                             f"answered")
    result.notes.append("Modbus has no names: name the registers listed under draft.found "
                        "(table, register, type, scale) as points")
    return result
