"""The Modbus driver's split of a refused block (issue 29, defect 1), against a device model
in the test: registers 0–1 and 10–11 served, the gap between them not (exception 2)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

from services.gateway.drivers.base import SPLIT_RETRY_READS
from services.gateway.drivers.modbus import ModbusTcpDriver
from shared.fieldmap.mapping import parse_mapping

SERVED = {0: 7, 1: 8, 10: 9, 11: 10}


@dataclass
class _Answer:
    registers: list[int]
    exception_code: int | None = None

    def isError(self) -> bool:      # pymodbus's name
        return self.exception_code is not None


class GappyDevice(ModbusTcpDriver):
    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.asked: list[tuple[int, int]] = []

    async def _call(self, what: str, fn: Any, start: int, count: int = 1, **kw: Any) -> Any:
        self._health.requests += 1
        self.asked.append((start, count))
        regs = [SERVED.get(r) for r in range(start, start + count)]
        if any(v is None for v in regs):
            return _Answer([], exception_code=2)
        return _Answer([int(v) for v in regs if v is not None])


def test_a_block_refused_for_its_gap_is_read_point_by_point() -> None:
    m = parse_mapping({"devices": [{"id": "d", "protocol": "modbus_tcp", "port": 5020}],
                       "points": [{"id": f"r{r}", "device": "d", "kind": "measurement",
                                   "address": {"table": "input", "register": r}}
                                  for r in (0, 1, 10, 11)]})
    drv = GappyDevice(m.devices[0])

    async def main() -> None:
        got = await drv.read_many(m.points)
        assert {pid: r.value for pid, r in got.items()} == {"r0": 7, "r1": 8, "r10": 9,
                                                            "r11": 10}
        assert drv.asked == [(0, 12), (0, 1), (1, 1), (10, 1), (11, 1)]
        assert drv.split_blocks and not drv.alone_points
        drv.asked.clear()
        await drv.read_many(m.points)
        assert drv.asked == [(0, 1), (1, 1), (10, 1), (11, 1)]     # no failing block again
        for _ in range(SPLIT_RETRY_READS):
            drv.asked.clear()
            await drv.read_many(m.points)
        assert drv.asked[0] == (0, 12)                             # tried whole again
    asyncio.run(main())
