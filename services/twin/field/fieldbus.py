"""Field servers of the virtual building: Modbus TCP (pymodbus) and OPC UA (asyncua).

Both lay the points out as a mapping file says (``shared.fieldmap.mapping``) and share one
small interface the virtual building drives: ``start`` / ``stop`` the server, ``publish``
engineering values of the points the site reports (measurements, the alive counter), read what
a client ``written`` into the points it writes (set-points, heartbeat, enable), ``zero`` every
value (a restarted PLC). :class:`HangServer` takes a stopped server's port and accepts
connections without ever answering.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Iterable
from typing import Any, Protocol

from shared.fieldmap.mapping import (
    DataType,
    Device,
    GatewayMapping,
    ModbusAddress,
    ModbusTable,
    OpcuaAddress,
    Point,
    PointKind,
    decode_registers,
    encode_registers,
    raw_range,
    register_count,
)

log = logging.getLogger("resems.vbuilding")

READ_KINDS = (PointKind.measurement, PointKind.alive_counter)
WRITE_KINDS = (PointKind.setpoint, PointKind.heartbeat, PointKind.enable)


def to_raw(point: Point, value: float) -> float:
    """Engineering → raw, clipped to the raw type's range (a PLC saturates, it does not wrap)."""
    lo, hi = raw_range(point.address.type)
    raw = point.to_raw(value) if math.isfinite(value) else 0.0
    return min(max(raw, lo), hi)


class FieldServer(Protocol):
    port: int

    async def start(self) -> None: ...

    async def stop(self) -> None: ...

    async def publish(self, values: dict[str, float]) -> None: ...

    async def written(self) -> dict[str, float]: ...

    async def zero(self) -> None: ...


# --- Modbus TCP ----------------------------------------------------------------------------------
_TABLE_OF_FC = {1: ModbusTable.coil, 5: ModbusTable.coil, 15: ModbusTable.coil,
                2: ModbusTable.discrete, 3: ModbusTable.holding, 6: ModbusTable.holding,
                16: ModbusTable.holding, 23: ModbusTable.holding, 4: ModbusTable.input}
_BIT_TABLES = (ModbusTable.coil, ModbusTable.discrete)


class ModbusFieldServer:
    """One Modbus TCP device of the mapping, served by pymodbus on loopback.

    The four tables live here (16-bit registers; coils and discrete inputs packed 16 per
    register, as pymodbus stores them); pymodbus's datastore is synchronised from them on every
    request (its ``action`` hook), and a client's writes are copied back.
    """

    def __init__(self, mapping: GatewayMapping, device: Device, host: str = "127.0.0.1") -> None:
        self.device, self.host, self.port = device, host, device.port
        self.points = [p for p in mapping.points_of(device.id)]
        size = {t: 1 for t in ModbusTable}
        for p in self.points:
            a = p.address
            assert isinstance(a, ModbusAddress)
            end = a.reg + register_count(a.type)
            size[a.table] = max(size[a.table], (end + 15) // 16 if a.table in _BIT_TABLES else end)
        self.tables: dict[ModbusTable, list[int]] = {t: [0] * n for t, n in size.items()}
        self._server: Any = None
        self._task: asyncio.Task[None] | None = None

    # the pymodbus side
    async def _action(self, function_code: int, start_address: int, address: int, count: int,
                      registers: list[int], values: list[int] | list[bool] | None) -> None:
        table = _TABLE_OF_FC.get(function_code)
        if table is None:
            return None
        mine = self.tables[table]
        registers[0:len(mine)] = mine
        if values is not None and table in (ModbusTable.holding, ModbusTable.coil):
            if table is ModbusTable.holding:
                i = address - start_address
                mine[i:i + len(values)] = [int(v) for v in values]
            else:
                for j, v in enumerate(values):
                    self._set_bit(mine, address + j, bool(v))
        return None

    @staticmethod
    def _set_bit(regs: list[int], bit: int, on: bool) -> None:
        r, b = divmod(bit, 16)
        regs[r] = (regs[r] | (1 << b)) if on else (regs[r] & ~(1 << b))

    @staticmethod
    def _get_bit(regs: list[int], bit: int) -> bool:
        r, b = divmod(bit, 16)
        return bool((regs[r] >> b) & 1)

    def _device(self) -> Any:
        from pymodbus.simulator import SimData, SimDevice
        from pymodbus.simulator.simutils import DataType as SimType

        def block(table: ModbusTable) -> list[SimData]:
            kind = SimType.BITS if table in _BIT_TABLES else SimType.REGISTERS
            return [SimData(0, count=len(self.tables[table]), values=0, datatype=kind)]

        return SimDevice(id=self.device.unit_id, simdata=(
            block(ModbusTable.coil), block(ModbusTable.discrete), block(ModbusTable.holding),
            block(ModbusTable.input)), action=self._action)

    async def start(self) -> None:
        from pymodbus.server import ModbusTcpServer

        logging.getLogger("pymodbus").setLevel(logging.ERROR)

        server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        self._server = server
        self._task = asyncio.create_task(server.serve_forever(), name=f"modbus:{self.port}")
        for _ in range(100):   # until it listens
            if _listening(self.host, self.port):
                return
            await asyncio.sleep(0.02)
        raise OSError(f"the Modbus server did not start listening on {self.host}:{self.port}")

    async def stop(self) -> None:
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.shutdown()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        self._server, self._task = None, None

    # the plant side
    def _put(self, p: Point, value: float) -> None:
        a = p.address
        assert isinstance(a, ModbusAddress)
        regs = self.tables[a.table]
        if a.table in _BIT_TABLES:
            self._set_bit(regs, a.reg, bool(value))
            return
        raw = to_raw(p, value)
        words = encode_registers(raw, a.type, self.device.byte_order, self.device.word_order)
        regs[a.reg:a.reg + len(words)] = words

    def _get(self, p: Point) -> float:
        a = p.address
        assert isinstance(a, ModbusAddress)
        regs = self.tables[a.table]
        if a.table in _BIT_TABLES:
            return 1.0 if self._get_bit(regs, a.reg) else 0.0
        n = register_count(a.type)
        raw = decode_registers(regs[a.reg:a.reg + n], a.type, self.device.byte_order,
                               self.device.word_order)
        return p.to_eng(raw)

    async def publish(self, values: dict[str, float]) -> None:
        for p in self.points:
            if p.kind in READ_KINDS and p.id in values:
                self._put(p, values[p.id])

    async def written(self) -> dict[str, float]:
        return {p.id: self._get(p) for p in self.points if p.kind in WRITE_KINDS}

    async def zero(self) -> None:
        for regs in self.tables.values():
            regs[:] = [0] * len(regs)


# --- OPC UA --------------------------------------------------------------------------------------
def _variant_type(dtype: DataType) -> Any:
    from asyncua import ua

    return {DataType.bool: ua.VariantType.Boolean, DataType.int16: ua.VariantType.Int16,
            DataType.uint16: ua.VariantType.UInt16, DataType.int32: ua.VariantType.Int32,
            DataType.uint32: ua.VariantType.UInt32, DataType.int64: ua.VariantType.Int64,
            DataType.uint64: ua.VariantType.UInt64, DataType.float32: ua.VariantType.Float,
            DataType.float64: ua.VariantType.Double}[dtype]


def _python_value(dtype: DataType, raw: float) -> bool | int | float:
    if dtype is DataType.bool:
        return bool(raw)
    if dtype in (DataType.float32, DataType.float64):
        return float(raw)
    return round(raw)


OPCUA_NAMESPACE = "urn:resems:building"


class OpcuaFieldServer:
    """One OPC UA server of the mapping (asyncua), security none, nodes as the file names them.

    Variables are created under Objects/Building with the node ids of the mapping (the
    namespace ``urn:resems:building`` is registered first, so it has index 2); the points the
    site writes are writable by clients, the others read-only.
    """

    def __init__(self, mapping: GatewayMapping, device: Device, host: str = "127.0.0.1") -> None:
        self.device, self.host, self.port = device, host, device.port
        self.points = [p for p in mapping.points_of(device.id)]
        self._server: Any = None
        self._nodes: dict[str, Any] = {}
        self._zero = False

    async def start(self) -> None:
        from asyncua import Server, ua

        for name in ("asyncua", "asyncua.server", "asyncua.common"):
            logging.getLogger(name).setLevel(logging.ERROR)
        server = Server()
        await server.init()
        server.set_endpoint(self.device.url.replace(self.device.host, self.host, 1))
        server.set_server_name("resEMS virtual building")
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await server.register_namespace(OPCUA_NAMESPACE)
        folder = await server.nodes.objects.add_folder(idx, "Building")
        self._nodes = {}
        for p in self.points:
            a = p.address
            assert isinstance(a, OpcuaAddress)
            node_id = ua.NodeId.from_string(a.node_id)
            vtype = _variant_type(a.type)
            value = _python_value(a.type, 0.0)
            node = await folder.add_variable(node_id, p.id, ua.Variant(value, vtype))
            if p.kind in WRITE_KINDS:
                await node.set_writable()
            self._nodes[p.id] = node
        await server.start()
        self._server = server

    async def stop(self) -> None:
        if self._server is not None:
            with contextlib.suppress(Exception):
                await self._server.stop()
        self._server = None

    async def _write(self, p: Point, value: float) -> None:
        from asyncua import ua

        a = p.address
        assert isinstance(a, OpcuaAddress)
        raw = to_raw(p, value)
        node = self._nodes[p.id]
        dv = ua.DataValue(ua.Variant(_python_value(a.type, raw), _variant_type(a.type)))
        await self._server.write_attribute_value(node.nodeid, dv)

    async def publish(self, values: dict[str, float]) -> None:
        if self._server is None:
            return
        for p in self.points:
            if p.kind in READ_KINDS and p.id in values:
                await self._write(p, values[p.id])

    async def written(self) -> dict[str, float]:
        if self._server is None:
            return {}
        out = {}
        for p in self.points:
            if p.kind in WRITE_KINDS:
                raw = await self._nodes[p.id].read_value()
                out[p.id] = p.to_eng(float(raw))
        return out

    async def zero(self) -> None:
        if self._server is None:
            return
        for p in self.points:
            await self._write(p, p.to_eng(0.0))


# --- a hung device ---------------------------------------------------------------------------------
class HangServer:
    """Accepts TCP connections on a port and never answers (a hung device's network stack)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._server: asyncio.Server | None = None
        self._writers: list[asyncio.StreamWriter] = []

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.append(writer)
        with contextlib.suppress(Exception):
            while await reader.read(4096):
                pass   # swallow the request, answer nothing

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self.port,
                                                  reuse_address=True)

    async def stop(self) -> None:
        for w in self._writers:
            with contextlib.suppress(Exception):
                w.close()
        self._writers.clear()
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
        self._server = None


def _listening(host: str, port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def field_server(mapping: GatewayMapping, device: Device, host: str = "127.0.0.1") -> FieldServer:
    """The server for a device's protocol."""
    from shared.fieldmap.mapping import Protocol as Proto

    if device.protocol is Proto.modbus_tcp:
        return ModbusFieldServer(mapping, device, host)
    if device.protocol is Proto.opcua:
        return OpcuaFieldServer(mapping, device, host)
    if device.protocol is Proto.bacnet_ip:
        from services.twin.field.bacnet_server import BacnetFieldServer

        return BacnetFieldServer(mapping, device, host)
    raise ValueError(f"device {device.id!r}: the virtual building serves Modbus TCP, OPC UA "
                     f"and BACnet/IP, not {device.protocol.value}")


def devices_served(mapping: GatewayMapping) -> Iterable[Device]:
    return mapping.devices
