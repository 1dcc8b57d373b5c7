"""Modbus TCP driver (pymodbus 3.16 ``AsyncModbusTcpClient``; ``device_id=`` is the unit id).

Reads are grouped per table into contiguous requests (gaps up to :data:`MAX_GAP` registers,
at most the device's ``max_registers_per_read``). A Modbus exception response to a request of
several points is not blamed on all of them: the request is retried point by point, only the
points the device refuses on their own are marked refused (with their own address in the
message), and the split is remembered — the next polls read those points alone and the rest
in blocks without them (a block whose points all read alone, but not together, is read point
by point: its gap registers are not served), and try them in a block again after
:data:`SPLIT_RETRY_READS` polls (a device whose address map was fixed goes back to one
request). A timeout or a lost connection raises
:class:`~services.gateway.drivers.base.DeviceUnavailable`. pymodbus's own reconnect is off:
the runtime's poller reconnects with its backoff.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from typing import Any

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from services.gateway.drivers.base import (
    SPLIT_RETRY_READS,
    DeviceUnavailable,
    Driver,
    PointRefused,
    RawReading,
    release_raw,
)
from shared.fieldmap.mapping import (
    DataType,
    Device,
    ModbusAddress,
    ModbusTable,
    Point,
    decode_registers,
    encode_registers,
    register_count,
)

# pymodbus logs every timeout and lost connection as an error; the driver reports them itself
# (DriverHealth, point quality), so only pymodbus's critical messages pass
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

MAX_GAP = 8          # registers read across between two points rather than a second request
MAX_BITS = 1968      # coils / discrete inputs per request (Modbus allows 2000)

Block = tuple[ModbusTable, int, int]     # table, start, count of one read request


def _addr(point: Point) -> ModbusAddress:
    if not isinstance(point.address, ModbusAddress):
        raise PointRefused(f"point {point.id!r} has no Modbus address")
    return point.address


def plan_reads(points: Sequence[Point], max_registers: int) -> list[tuple[ModbusTable, int, int,
                                                                          list[Point]]]:
    """Group points into read requests: (table, start, count, points)."""
    out: list[tuple[ModbusTable, int, int, list[Point]]] = []
    for table in ModbusTable:
        pts = sorted((p for p in points if _addr(p).table is table), key=lambda p: _addr(p).reg)
        bits = table in (ModbusTable.coil, ModbusTable.discrete)
        limit = MAX_BITS if bits else max_registers
        group: list[Point] = []
        start = end = 0
        for p in pts:
            a = _addr(p)
            p_end = a.reg + (1 if bits else register_count(a.type))
            if group and a.reg <= end + MAX_GAP and p_end - start <= limit:
                group.append(p)
                end = max(end, p_end)
                continue
            if group:
                out.append((table, start, end - start, group))
            group, start, end = [p], a.reg, p_end
        if group:
            out.append((table, start, end - start, group))
    return out


class ModbusTcpDriver(Driver):
    """One Modbus TCP server (one unit id)."""

    def __init__(self, device: Device) -> None:
        super().__init__(device)
        self._client: AsyncModbusTcpClient | None = None
        # points refused on their own → polls left before they are read in a block again
        self.alone_points: dict[str, int] = {}
        # blocks refused whole whose every point reads alone (unserved gap registers) →
        # polls left before the whole block is tried again
        self.split_blocks: dict[Block, int] = {}

    def _new_client(self) -> AsyncModbusTcpClient:
        d = self.device
        return AsyncModbusTcpClient(d.host, port=d.port, timeout=d.timeout_s, retries=d.retries,
                                    reconnect_delay=0, name=f"gateway-{d.id}")

    async def connect(self) -> None:
        await self.close()
        client = self._new_client()

        async def _connect() -> bool:
            return bool(await client.connect())

        try:
            ok = await self._bounded(_connect(), "connect")
        except DeviceUnavailable:
            client.close()
            raise
        if not ok:
            client.close()
            self._failed(f"connect to {self.device.host}:{self.device.port} failed")
            raise DeviceUnavailable(self._health.last_error)
        self._client = client
        self._health.connected = True
        self._health.connects += 1

    async def close(self) -> None:
        if self._client is not None:
            with contextlib.suppress(Exception):   # a broken connection may fail to close
                self._client.close()
        self._client = None
        self._health.connected = False

    def _require(self) -> AsyncModbusTcpClient:
        if self._client is None or not self._client.connected:
            self._health.connected = False
            raise DeviceUnavailable(f"device {self.device.id!r}: not connected")
        return self._client

    async def _call(self, what: str, fn: Any, *args: Any, **kw: Any) -> Any:
        client = self._require()

        async def _run() -> Any:
            try:
                return await fn(client, *args, device_id=self.device.unit_id, **kw)
            except ModbusException as exc:
                if "No response" in str(exc):     # pymodbus's own timeout
                    d = self.device
                    raise DeviceUnavailable(f"{what}: no answer within {d.timeout_s:g} s "
                                            f"({d.retries + 1} attempt(s))") from None
                raise DeviceUnavailable(f"{what}: {exc}") from None

        try:
            return await self._bounded(_run(), what)
        except DeviceUnavailable:
            await self.close()
            raise

    async def _read_block(self, table: ModbusTable, start: int, count: int,
                          group: Sequence[Point], out: dict[str, RawReading]) -> bool:
        """Read one request's points into ``out``; False when the device answered it with a
        Modbus exception (``out`` then holds that error for each of them)."""
        readers = {ModbusTable.holding: AsyncModbusTcpClient.read_holding_registers,
                   ModbusTable.input: AsyncModbusTcpClient.read_input_registers,
                   ModbusTable.coil: AsyncModbusTcpClient.read_coils,
                   ModbusTable.discrete: AsyncModbusTcpClient.read_discrete_inputs}
        d = self.device
        rr = await self._call(f"read {table.value} {start}+{count}", readers[table], start,
                              count=count)
        if rr.isError():
            msg = f"Modbus exception {getattr(rr, 'exception_code', '?')} reading " \
                  f"{table.value} {start}+{count}"
            for p in group:
                out[p.id] = RawReading(None, error=msg)
            return False
        if table in (ModbusTable.coil, ModbusTable.discrete):
            bits = list(rr.bits)
            for p in group:
                out[p.id] = RawReading(1.0 if bits[_addr(p).reg - start] else 0.0)
            return True
        regs = list(rr.registers)
        for p in group:
            a = _addr(p)
            off = a.reg - start
            words = regs[off:off + register_count(a.type)]
            out[p.id] = RawReading(decode_registers(words, a.type, d.byte_order, d.word_order))
        return True

    async def _read_points_alone(self, table: ModbusTable, group: Sequence[Point],
                                 out: dict[str, RawReading]) -> None:
        bits = table in (ModbusTable.coil, ModbusTable.discrete)
        for p in group:
            a = _addr(p)
            await self._read_block(table, a.reg, 1 if bits else register_count(a.type), [p], out)

    async def read_many(self, points: Sequence[Point]) -> dict[str, RawReading]:
        out: dict[str, RawReading] = {}
        # points the device refused on their own: read alone (each its own failing request),
        # out of the blocks, until they are tried in a block again
        for pid, left in list(self.alone_points.items()):
            if left <= 0:
                del self.alone_points[pid]
            else:
                self.alone_points[pid] = left - 1
        alone = [p for p in points if p.id in self.alone_points]
        blocked = [p for p in points if p.id not in self.alone_points]
        for table, start, count, group in plan_reads(blocked, self.device.max_registers_per_read):
            block = (table, start, count)
            left = self.split_blocks.get(block)
            if left is not None and left > 0:
                self.split_blocks[block] = left - 1
                await self._read_points_alone(table, group, out)
                continue
            if await self._read_block(table, start, count, group, out):
                self.split_blocks.pop(block, None)
                continue
            if len(group) > 1:
                # one bad address must not take its neighbours down: each point on its own
                await self._read_points_alone(table, group, out)
                refused = [p.id for p in group if out[p.id].error is not None]
                for pid in refused:
                    self.alone_points[pid] = SPLIT_RETRY_READS
                if not refused:    # each point reads alone, the block does not: its gaps
                    self.split_blocks[block] = SPLIT_RETRY_READS
        for p in alone:
            a = _addr(p)
            bits = a.table in (ModbusTable.coil, ModbusTable.discrete)
            await self._read_block(a.table, a.reg, 1 if bits else register_count(a.type), [p],
                                   out)
        self._health.extra["points_read_alone"] = len(self.alone_points)
        self._health.extra["split_blocks"] = len(self.split_blocks)
        return out

    async def write(self, point: Point, raw: float, priority: int | None = None) -> None:
        a = _addr(point)
        if not a.writable:
            raise PointRefused(f"point {point.id!r}: {a.table.value} is read-only")
        if a.table is ModbusTable.coil:
            rr = await self._call(f"write coil {a.reg}", AsyncModbusTcpClient.write_coil, a.reg,
                                  bool(raw))
        else:
            try:
                regs = encode_registers(raw, a.type, self.device.byte_order,
                                        self.device.word_order)
            except ValueError as exc:
                raise PointRefused(f"point {point.id!r}: {exc}") from None
            if len(regs) == 1 and a.type is not DataType.bool:
                rr = await self._call(f"write register {a.reg}",
                                      AsyncModbusTcpClient.write_register, a.reg, regs[0])
            else:
                rr = await self._call(f"write registers {a.reg}+{len(regs)}",
                                      AsyncModbusTcpClient.write_registers, a.reg, regs)
        if rr.isError():
            raise PointRefused(f"point {point.id!r}: Modbus exception "
                               f"{getattr(rr, 'exception_code', '?')} on write")

    async def release(self, point: Point, priority: int | None = None) -> None:
        await self.write(point, release_raw(point), priority)
