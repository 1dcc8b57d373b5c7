"""The point server (:mod:`services.twin.field.pointserver`) over Modbus TCP (pymodbus server)
and OPC UA (asyncua server), and :func:`field_server`, the server of a device's protocol: the
virtual building's field face, and the fixture of the gateway's driver contract, fault and
served tests and of the benchmark.

The servers, their faults and the two faces (the plant's ``publish`` / ``written``, the tests'
``set`` / ``get``) are described in :mod:`services.twin.field.pointserver`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass
from datetime import UTC
from pathlib import Path
from typing import Any

from services.twin.field.bacnet_server import BacnetPointServer
from services.twin.field.pointserver import LOOPBACK, WRITE_KINDS, FieldServer, HangServer
from shared.fieldmap.mapping import (
    DataType,
    GatewayMapping,
    ModbusAddress,
    ModbusTable,
    OpcuaAddress,
    OpcuaSecurityMode,
    Protocol,
    decode_registers,
    encode_registers,
    raw_range,
    register_count,
)

# --- Modbus TCP --------------------------------------------------------------------------------
_TABLE_OF_FC = {1: ModbusTable.coil, 5: ModbusTable.coil, 15: ModbusTable.coil,
                2: ModbusTable.discrete, 3: ModbusTable.holding, 6: ModbusTable.holding,
                16: ModbusTable.holding, 23: ModbusTable.holding, 4: ModbusTable.input}
_BIT_TABLES = (ModbusTable.coil, ModbusTable.discrete)


class ModbusPointServer(FieldServer):
    """The device's points as a pymodbus TCP server (unit id of the device)."""

    def __init__(self, mapping: GatewayMapping, device_id: str, **kw: Any) -> None:
        super().__init__(mapping, device_id, **kw)
        if self.device.protocol is not Protocol.modbus_tcp:
            raise ValueError(f"device {device_id!r} is not a Modbus TCP device")
        # each table as long as its last point reaches, as a real device's: a register beyond
        # is an illegal address (discovery's scan must see where the device ends); bits are
        # served in whole registers of 16
        size = {t: 1 for t in ModbusTable}
        for p in self.points.values():
            a = p.address
            assert isinstance(a, ModbusAddress)
            size[a.table] = max(size[a.table], a.reg + register_count(a.type))
        self.tables: dict[ModbusTable, list[int]] = {t: [0] * size[t] for t in ModbusTable}
        self._server: Any = None
        self._hung: asyncio.Event | None = None

    async def hang(self) -> None:
        """The device hangs with its connections open: requests are taken and never answered
        (new connections too)."""
        if not self.running:
            await self.start()
        self._hung = asyncio.Event()

    async def start(self, *, zeros: bool = False) -> None:
        if self._hung is not None:     # answers again (the requests held meanwhile too)
            self._hung.set()
            self._hung = None
        await super().start(zeros=zeros)

    def _addr(self, point_id: str) -> ModbusAddress:
        a = self.points[point_id].address
        assert isinstance(a, ModbusAddress)
        return a

    async def _push(self, point_id: str) -> None:
        a, d = self._addr(point_id), self.device
        raw = self.raw[point_id]
        if a.table in _BIT_TABLES:
            self.tables[a.table][a.reg] = 1 if raw else 0
            return
        lo, hi = raw_range(a.type)
        raw = min(max(raw, lo), hi)
        regs = encode_registers(raw, a.type, d.byte_order, d.word_order)
        self.tables[a.table][a.reg:a.reg + len(regs)] = regs

    def _pull(self, point_id: str) -> None:
        a, d = self._addr(point_id), self.device
        if a.table in _BIT_TABLES:
            self.raw[point_id] = float(self.tables[a.table][a.reg])
            return
        words = self.tables[a.table][a.reg:a.reg + register_count(a.type)]
        self.raw[point_id] = decode_registers(words, a.type, d.byte_order, d.word_order)

    async def _action(self, fc: int, start: int, address: int, count: int,
                      registers: list[int], values: list[int] | list[bool] | None) -> None:
        from pymodbus.simulator.simutils import SimUtils

        if self._hung is not None:
            await self._hung.wait()
        table = _TABLE_OF_FC.get(fc)
        if table is None:
            return None
        mine = self.tables[table]
        if values is not None:          # a write: into the table first
            for i, v in enumerate(values):
                if 0 <= address + i < len(mine):
                    mine[address + i] = int(v)
            return None
        if table in _BIT_TABLES:        # a read: the table into pymodbus's registers
            n = 16 * len(registers)
            bits = [bool(b) for b in mine[16 * start:16 * start + n]]
            registers[:] = SimUtils.bitsToRegisters(bits + [False] * (n - len(bits)))
        else:
            for j in range(len(registers)):
                if start + j < len(mine):
                    registers[j] = mine[start + j]
        return None

    async def _serve(self) -> None:
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import DataType as SimType
        from pymodbus.simulator import SimData, SimDevice

        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
        t = self.tables

        def regs(table: ModbusTable) -> list[SimData]:
            return [SimData(0, count=len(t[table]), values=0, datatype=SimType.REGISTERS)]

        def bits(table: ModbusTable) -> list[SimData]:
            n = 16 * ((len(t[table]) + 15) // 16)
            return [SimData(0, values=[False] * n, datatype=SimType.BITS)]

        dev = SimDevice(self.device.unit_id, simdata=(bits(ModbusTable.coil),
                                                      bits(ModbusTable.discrete),
                                                      regs(ModbusTable.holding),
                                                      regs(ModbusTable.input)),
                        action=self._action)
        self._server = ModbusTcpServer(dev, address=(self.host, self.port))
        await self._server.serve_forever(background=True)

    async def _unserve(self) -> None:
        if self._hung is not None:
            self._hung.set()
            self._hung = None
        if self._server is not None:
            await self._server.shutdown()
        self._server = None


# --- OPC UA ------------------------------------------------------------------------------------
OPCUA_APPLICATION_URI = "urn:resems:vbuilding"


@dataclass(frozen=True)
class OpcuaServerSecurity:
    """A secure endpoint: Basic256Sha256 with message signing (``sign``) or signing and
    encryption (``sign_and_encrypt``) — the only endpoint then offered — under the server's
    certificate (DER or PEM) and private key (PEM). Client certificates are accepted as the
    asyncua server does by default (a test building: the gateway's side pins the server)."""

    mode: OpcuaSecurityMode
    certificate: Path
    private_key: Path

    def __post_init__(self) -> None:
        if self.mode is OpcuaSecurityMode.none:
            raise ValueError("a secure endpoint signs: sign or sign_and_encrypt")
        for what, path in (("certificate", self.certificate), ("private key", self.private_key)):
            if not path.is_file():
                raise ValueError(f"OPC UA server {what} {str(path)!r} is not a file")

    @property
    def policy(self) -> Any:
        from asyncua import ua

        return (ua.SecurityPolicyType.Basic256Sha256_Sign if self.mode is OpcuaSecurityMode.sign
                else ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)


async def make_certificate(directory: Path, name: str, *, client: bool = False,
                           host: str = LOOPBACK) -> tuple[Path, Path]:
    """A self-signed certificate (DER) and its private key (PEM, 0600) in ``directory``, made
    with asyncua's helper where they are not there yet; ``client``: for a client (the
    gateway), else for this server. Returns (certificate, key)."""
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    directory.mkdir(parents=True, exist_ok=True)
    cert, key = directory / f"{name}-cert.der", directory / f"{name}-key.pem"
    if not (cert.is_file() and key.is_file()):
        usage = ExtendedKeyUsageOID.CLIENT_AUTH if client else ExtendedKeyUsageOID.SERVER_AUTH
        uri = "urn:freeopcua:client" if client else OPCUA_APPLICATION_URI
        await setup_self_signed_certificate(key, cert, uri, host, [usage],
                                            {"commonName": f"resems {name}"})
        key.chmod(0o600)
    return cert, key


class OpcuaPointServer(FieldServer):
    """The device's points as variables of an asyncua server (namespace ``urn:resems:building``
    registered first, so ``ns=2``); with ``security`` only that secure endpoint."""

    NAMESPACE = "urn:resems:building"

    def __init__(self, mapping: GatewayMapping, device_id: str, *,
                 security: OpcuaServerSecurity | None = None, **kw: Any) -> None:
        super().__init__(mapping, device_id, **kw)
        if self.device.protocol is not Protocol.opcua:
            raise ValueError(f"device {device_id!r} is not an OPC UA device")
        self.security = security
        self._server: Any = None
        self._nodes: dict[str, Any] = {}

    async def hang(self) -> None:
        """The server hangs with its connections open: every request that arrives (on open
        connections and new ones) is swallowed, never answered."""
        if not self.running:
            await self.start()
        _install_hang_hook()
        _HUNG_SERVERS.add(id(self._server.iserver))

    async def _release_hold(self) -> None:
        if self._server is None or id(self._server.iserver) not in _HUNG_SERVERS:
            return
        _HUNG_SERVERS.discard(id(self._server.iserver))
        # the swallowed bytes broke those connections' framing: close them, clients reconnect
        for client in list(self._server.bserver.clients if self._server.bserver else []):
            if client.transport is not None:
                client.transport.close()

    async def start(self, *, zeros: bool = False) -> None:
        await self._release_hold()
        await super().start(zeros=zeros)

    def _variant(self, point_id: str, raw: float) -> Any:
        a = self.points[point_id].address
        assert isinstance(a, OpcuaAddress)
        return _variant(raw, a.type)

    async def _push(self, point_id: str) -> None:
        node = self._nodes.get(point_id)
        if node is not None and self._server is not None:
            # straight into the address space, as the device's own logic would
            from asyncua import ua

            await self._server.iserver.aspace.write_attribute_value(
                node.nodeid, ua.AttributeIds.Value, self._datavalue(point_id))

    def _datavalue(self, point_id: str) -> Any:
        """The point's value with its explicit variant type, stamped with the device's clock
        (the site clock: the simulated time on an accelerated site) as a PLC stamps a value
        when it sets it — Source- and ServerTimestamp alike, the server being the device."""
        from asyncua import ua

        now = ua.DateTime.fromtimestamp(self.clock.now().timestamp(), tz=UTC)
        return ua.DataValue(self._variant(point_id, self.raw[point_id]), SourceTimestamp=now,
                            ServerTimestamp=now)

    def _pull(self, point_id: str) -> None:
        node = self._nodes.get(point_id)
        if node is not None and self._server is not None:
            from asyncua import ua

            dv = self._server.iserver.aspace.read_attribute_value(node.nodeid,
                                                                  ua.AttributeIds.Value)
            v = dv.Value.Value if dv.Value is not None else None
            if isinstance(v, bool | int | float):
                self.raw[point_id] = float(v)

    async def _serve(self) -> None:
        from asyncua import Server, ua

        if self._server is not None:     # a restart: the address space is kept
            await self._server.start()
            return
        for name in ("asyncua", "asyncua.server", "asyncua.common"):
            logging.getLogger(name).setLevel(logging.ERROR)
        server = Server()
        await server.init()     # ~4 s: the standard address space; restarts reuse it
        server.set_endpoint(self.device.url.replace(self.device.host, self.host, 1))
        server.set_server_name("resEMS virtual building")
        if self.security is None:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        else:
            await server.set_application_uri(OPCUA_APPLICATION_URI)
            server.set_security_policy([self.security.policy])
            await server.load_certificate(str(self.security.certificate))
            await server.load_private_key(str(self.security.private_key))
        idx = await server.register_namespace(self.NAMESPACE)
        objects = server.nodes.objects
        folder = await objects.add_folder(idx, "Building")
        for pid, p in self.points.items():
            a = p.address
            assert isinstance(a, OpcuaAddress)
            node = await folder.add_variable(ua.NodeId.from_string(a.node_id),
                                             ua.QualifiedName(pid, idx),
                                             self._variant(pid, self.raw[pid]))
            if not self.commands_only or p.kind in WRITE_KINDS:
                await node.set_writable()
            self._nodes[pid] = node
        self._server = server
        for pid in self.points:   # every value stamped from the start
            await self._push(pid)
        await server.start()

    async def _unserve(self) -> None:
        await self._release_hold()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.stop()


def _variant(raw: float, dtype: DataType) -> Any:
    """A raw value as the OPC UA variant of its data type."""
    from asyncua import ua

    vt = {DataType.bool: ua.VariantType.Boolean, DataType.int16: ua.VariantType.Int16,
          DataType.uint16: ua.VariantType.UInt16, DataType.int32: ua.VariantType.Int32,
          DataType.uint32: ua.VariantType.UInt32, DataType.int64: ua.VariantType.Int64,
          DataType.uint64: ua.VariantType.UInt64, DataType.float32: ua.VariantType.Float,
          DataType.float64: ua.VariantType.Double}[dtype]
    if dtype is DataType.bool:
        return ua.Variant(bool(raw), vt)
    if dtype in (DataType.float32, DataType.float64):
        return ua.Variant(float(raw), vt)
    return ua.Variant(round(raw), vt)


_HUNG_SERVERS: set[int] = set()   # id() of the asyncua internal servers that hang


def _install_hang_hook() -> None:
    """Let :meth:`OpcuaPointServer.hang` swallow requests: asyncua's server protocol drops the
    data it receives while its server hangs (installed once; other servers are untouched)."""
    from asyncua.server.binary_server_asyncio import OPCUAProtocol

    if getattr(OPCUAProtocol, "_resems_hang_hook", False):
        return
    original = OPCUAProtocol.data_received

    def data_received(self: Any, data: bytes) -> None:
        if id(self.iserver) in _HUNG_SERVERS:
            return
        original(self, data)

    OPCUAProtocol.data_received = data_received  # type: ignore[method-assign]
    OPCUAProtocol._resems_hang_hook = True       # type: ignore[attr-defined]


def field_server(mapping: GatewayMapping, device_id: str, **kw: Any) -> FieldServer:
    """The point server for a device's protocol (``kw``: :class:`FieldServer`'s options)."""
    protocol = mapping.device(device_id).protocol
    if protocol is Protocol.modbus_tcp:
        return ModbusPointServer(mapping, device_id, **kw)
    if protocol is Protocol.bacnet_ip:
        return BacnetPointServer(mapping, device_id, **kw)
    if protocol is Protocol.opcua:
        return OpcuaPointServer(mapping, device_id, **kw)
    raise ValueError(f"device {device_id!r}: served are Modbus TCP, OPC UA and BACnet/IP, "
                     f"not {protocol.value}")


def with_port(mapping: GatewayMapping, device_id: str, port: int,
              host: str = LOOPBACK) -> GatewayMapping:
    """The mapping with one device moved to ``host:port`` (its OPC UA endpoint too)."""
    devices = []
    for d in mapping.devices:
        if d.id == device_id:
            upd: dict[str, Any] = {"host": host, "port": port}
            if d.protocol is Protocol.opcua:
                path = (d.endpoint or "opc.tcp://x/").split("/", 3)
                upd["endpoint"] = f"opc.tcp://{host}:{port}/" + (path[3] if len(path) > 3 else "")
            d = d.model_copy(update=upd)
        devices.append(d)
    return mapping.model_copy(update={"devices": devices})


__all__ = ["LOOPBACK", "BacnetPointServer", "DataType", "FieldServer", "HangServer",
           "ModbusPointServer", "OpcuaPointServer", "OpcuaServerSecurity", "field_server",
           "make_certificate", "with_port"]
