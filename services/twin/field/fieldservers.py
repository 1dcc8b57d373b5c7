"""Point-table field servers on loopback: a mapping's points served over Modbus TCP (pymodbus
server) or OPC UA (asyncua server), for the driver contract tests, the fault tests and the
benchmark.

A server holds one raw value per point of one device and lets the caller play the faults of a
real site: :meth:`~FieldServer.stop` (the process dies: connections close, the port refuses),
:meth:`~FieldServer.hang` (connections stay open and requests are never answered),
:meth:`~FieldServer.start` again after a stop (with ``zeros=True`` every value is 0, as a
device restarted without its configuration), and :meth:`~FieldServer.freeze` (values and the
alive counter stop changing). The alive counter, if the mapping has one, counts up every
``alive_period_s``.

This is a test fixture of the protocols, not a building: the virtual building
(``services/twin/field``) serves a simulated plant.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import logging
from typing import Any

from shared.fieldmap.mapping import (
    DataType,
    Device,
    GatewayMapping,
    ModbusAddress,
    ModbusTable,
    OpcuaAddress,
    Point,
    PointKind,
    Protocol,
    decode_registers,
    encode_registers,
    raw_range,
    register_count,
)

LOOPBACK = "127.0.0.1"


class _BlackHole:
    """A TCP listener that accepts connections and never answers (a hung device)."""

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

    def __init__(self, mapping: GatewayMapping, device_id: str, *,
                 alive_period_s: float | None = 0.2) -> None:
        self.mapping = mapping
        self.device: Device = mapping.device(device_id)
        self.points: dict[str, Point] = {p.id: p for p in mapping.points_of(device_id)}
        self.raw: dict[str, float] = {pid: 0.0 for pid in self.points}
        self.alive_period_s = alive_period_s
        self.frozen = False
        self.running = False
        self._hole: _BlackHole | None = None
        self._ticker: asyncio.Task[None] | None = None
        alive = [p for p in self.points.values() if p.kind is PointKind.alive_counter]
        self.alive_point = alive[0] if alive else None

    @property
    def host(self) -> str:
        return self.device.host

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
        self._hole = _BlackHole(self.host, self.port)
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
        size = {t: 16 for t in ModbusTable}
        for p in self.points.values():
            a = p.address
            assert isinstance(a, ModbusAddress)
            size[a.table] = max(size[a.table], a.reg + register_count(a.type) + 1)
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
class OpcuaPointServer(FieldServer):
    """The device's points as variables of an asyncua server (namespace ``urn:resems:building``
    registered first, so ``ns=2``)."""

    NAMESPACE = "urn:resems:building"

    def __init__(self, mapping: GatewayMapping, device_id: str, **kw: Any) -> None:
        super().__init__(mapping, device_id, **kw)
        if self.device.protocol is not Protocol.opcua:
            raise ValueError(f"device {device_id!r} is not an OPC UA device")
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
        from services.gateway.drivers.opcua import variant

        a = self.points[point_id].address
        assert isinstance(a, OpcuaAddress)
        return variant(raw, a.type)

    async def _push(self, point_id: str) -> None:
        node = self._nodes.get(point_id)
        if node is not None and self._server is not None:
            # straight into the address space, as the device's own logic would
            from asyncua import ua

            await self._server.iserver.aspace.write_attribute_value(
                node.nodeid, ua.AttributeIds.Value,
                ua.DataValue(self._variant(point_id, self.raw[point_id])))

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
        server.set_endpoint(self.device.url)
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace(self.NAMESPACE)
        objects = server.nodes.objects
        folder = await objects.add_folder(idx, "resems")
        for pid, p in self.points.items():
            a = p.address
            assert isinstance(a, OpcuaAddress)
            node = await folder.add_variable(ua.NodeId.from_string(a.node_id),
                                             ua.QualifiedName(pid, idx),
                                             self._variant(pid, self.raw[pid]))
            await node.set_writable()
            self._nodes[pid] = node
        self._server = server
        await server.start()

    async def _unserve(self) -> None:
        await self._release_hold()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.stop()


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
    """The point-table server for a device's protocol."""
    if mapping.device(device_id).protocol is Protocol.modbus_tcp:
        return ModbusPointServer(mapping, device_id, **kw)
    if mapping.device(device_id).protocol is Protocol.bacnet_ip:
        # imported here: the BACnet server builds on this module's FieldServer
        from services.twin.field.bacnet_server import BacnetPointServer

        return BacnetPointServer(mapping, device_id, **kw)
    return OpcuaPointServer(mapping, device_id, **kw)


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


__all__ = ["DataType", "FieldServer", "ModbusPointServer", "OpcuaPointServer", "field_server",
           "with_port"]
