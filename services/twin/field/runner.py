"""The virtual building: the plant, its PLC and a field server on an (accelerated) site clock.

:class:`VirtualBuilding` runs in one asyncio loop:

* at each step boundary of the site clock (``shared.clock.SiteClock``; e.g. 900× real time:
  one 30-minute step every 2 s) it steps the plant with what the PLC holds — the EMS's
  set-points while the EMS is in control, else the local thermostat — and publishes the new
  measurement (zero-order hold: set-points written during step k act over k → k+1);
* every ``io_period_s`` (wall clock) it reads the heartbeat, enable and set-points a client
  wrote, runs the PLC's watchdog and increments the alive counter.

Faults (:class:`Fault`), injected with :meth:`VirtualBuilding.inject` or the control API:
``stop`` — the field server is gone (connections refused); ``hang`` — the port accepts
connections and never answers; ``zeros`` — the field server restarts serving zeros (every
register/variable 0, the alive counter stopped at 0, enable cleared: the PLC runs locally until
the EMS enables itself again); ``freeze`` — the published values and the alive counter stop
changing while the server keeps answering; ``none`` — back to normal (a stopped or hung
server starts again). The plant keeps running under every fault, as a building does.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from enum import StrEnum
from typing import Any

import numpy as np

from services.twin.field.bacnet_server import UdpHangServer
from services.twin.field.fieldservers import OpcuaServerSecurity, field_server
from services.twin.field.plant import (
    Mode,
    Plc,
    StepLog,
    VirtualPlant,
    local_thermostat,
    setpoint_names,
)
from services.twin.field.pointserver import FieldServer, HangServer
from shared.clock import SiteClock
from shared.fieldmap.mapping import GatewayMapping, PointKind, Protocol

log = logging.getLogger("resems.vbuilding")

ALIVE_MODULUS = 2**16   # the alive counter wraps like the uint16 it usually is


class Fault(StrEnum):
    none = "none"
    stop = "stop"
    hang = "hang"
    zeros = "zeros"
    freeze = "freeze"


@dataclass
class BuildingState:
    """What the virtual building is doing now (the control API's GET /state)."""

    step: int
    time_utc: datetime
    mode: Mode
    reason: str
    fault: Fault
    fault_state: str   # pending: the field server is still changing to ``fault``; applied
    enable: bool
    heartbeat: int | None
    heartbeat_age_s: float | None
    alive_counter: int
    steps_ems: int
    steps_local: int
    port: int
    protocol: str
    speed: float
    theta_degc: list[float] = field(default_factory=list)
    field_bus: dict[str, Any] = field(default_factory=dict)


class VirtualBuilding:
    """One plant behind one field server (the mapping's single device)."""

    def __init__(self, mapping: GatewayMapping, plant: VirtualPlant, clock: SiteClock, *,
                 host: str = "127.0.0.1", io_period_s: float = 0.05,
                 watchdog_s: float | None = None, history: int = 100_000,
                 anchor_clock: bool = False,
                 opcua_security: OpcuaServerSecurity | None = None) -> None:
        if len(mapping.devices) != 1:
            raise ValueError("the virtual building serves a mapping with one device")
        self.mapping, self.plant, self.clock, self.host = mapping, plant, clock, host
        self.device = mapping.devices[0]
        # the PLC counts the alive counter itself (alive_period_s=None); clients write only
        # the points a site writes
        # an OPC UA building may offer a secure endpoint instead of the plain one
        secure: dict[str, Any] = {} if opcua_security is None else {"security": opcua_security}
        self.server: FieldServer = field_server(mapping, self.device.id, host=host,
                                                alive_period_s=None, commands_only=True,
                                                clock=clock, **secure)
        # a server with priority arrays (BACnet) gets the PLC's own program at its priority
        self._command_local = getattr(self.server, "command_local", None)
        self._field_state = getattr(self.server, "field_state", None)
        self.hang_server: HangServer | UdpHangServer | None = None
        self.io_period_s = io_period_s
        self.watchdog_s = watchdog_s if watchdog_s is not None else 3.0 * mapping.heartbeat_period_s
        self.plc = Plc(watchdog_s=self.watchdog_s, clock=time.monotonic)
        self.fault = Fault.none          # the fault requested last
        self._applied = Fault.none       # the fault the field server is in
        self._changes: set[asyncio.Task[None]] = set()
        self._fault_lock = asyncio.Lock()
        self.alive = 0
        self.start_utc = plant.sim.start_utc
        self.ts_s = plant.building.ocp.ts_s
        self.logs: list[StepLog] = []
        self.history = history
        self.setpoint_ids = setpoint_names(plant.building)
        self._held: dict[str, float] = {}
        self._kinds = {p.id: p.kind for p in mapping.points}
        self._stop = asyncio.Event()
        self.started = asyncio.Event()
        self._lock = asyncio.Lock()
        self.steps_ems = 0
        self.steps_local = 0
        self.on_step: Callable[[StepLog], None] | None = None
        self.anchor_clock = anchor_clock   # True: step 0 begins when serving begins

    # --- lifecycle -------------------------------------------------------------------------
    async def start(self) -> None:
        await self.server.start()
        if self.anchor_clock:
            self.clock = SiteClock.accelerated(self.clock.speed, self.start_utc)
            self.server.clock = self.clock
        await self._publish()
        self.started.set()

    async def run(self) -> None:
        """Serve until :meth:`shutdown`: step at each boundary, poll the I/O in between."""
        io = asyncio.create_task(self._io_loop(), name="vbuilding-io")
        try:
            await self._step_loop()
        finally:
            io.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await io
            for change in list(self._changes):   # a fault change under way ends first
                with contextlib.suppress(Exception, asyncio.CancelledError):
                    await asyncio.wait_for(change, 30.0)
            await self._close_servers()
            self.plant.close()

    def shutdown(self) -> None:
        self._stop.set()

    async def _close_servers(self) -> None:
        await self.server.stop()
        if self.hang_server is not None:
            await self.hang_server.stop()
            self.hang_server = None

    # --- the clock --------------------------------------------------------------------------
    def boundary_wall(self, k: int) -> datetime:
        """Wall-clock time at which step k begins."""
        return self.clock.to_wall(self.start_utc + timedelta(seconds=self.ts_s * k))

    async def _sleep_until(self, wall: datetime) -> bool:
        """Sleep until ``wall``; True if stopped meanwhile."""
        left = (wall - datetime.now(wall.tzinfo)).total_seconds()
        if left <= 0:
            return self._stop.is_set()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._stop.wait(), left)
        return self._stop.is_set()

    async def _step_loop(self) -> None:
        while not self._stop.is_set():
            k = self.plant.step_index
            if await self._sleep_until(self.boundary_wall(k + 1)):
                return
            if datetime.now(UTC) < self.boundary_wall(k + 1):
                continue   # a held clock started meanwhile (or not yet): its boundary moved
            async with self._lock:
                await self._read_io()
                self._step_once()
                await self._publish()

    def _step_once(self) -> None:
        m = self.plant.current
        mode = self.plc.mode()
        if mode is Mode.ems:
            applied = self.plant.clip({n: self._held.get(n, 0.0) for n in self.setpoint_ids})
            self.steps_ems += 1
        else:
            applied = local_thermostat(self.plant.building, np.asarray(m.theta_degc))
            self.steps_local += 1
        entry = StepLog(step=m.step, time_utc=m.time_utc, mode=mode, reason=self.plc.reason,
                        applied=applied, theta_degc=list(m.theta_degc))
        self.plant.step(applied)
        self.logs.append(entry)
        if len(self.logs) > self.history:
            del self.logs[: len(self.logs) - self.history]
        if self.on_step is not None:
            self.on_step(entry)

    # --- I/O ----------------------------------------------------------------------------------
    async def _io_loop(self) -> None:
        while not self._stop.is_set():
            async with self._lock:
                await self._read_io()
                if self._normal():
                    self.alive = (self.alive + 1) % ALIVE_MODULUS
                    await self.server.publish({p.id: float(self.alive) for p in
                                               self.mapping.of_kind(PointKind.alive_counter)})
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._stop.wait(), self.io_period_s)

    async def _read_io(self) -> None:
        if {self.fault, self._applied} & {Fault.stop, Fault.hang}:
            return   # nothing reaches the PLC: its watchdog sees the heartbeat stop
        got = await self.server.written()
        hb = next((v for k, v in got.items() if self._kinds[k] is PointKind.heartbeat), None)
        en = next((v for k, v in got.items() if self._kinds[k] is PointKind.enable), None)
        self.plc.see(heartbeat=hb, enable=en)
        for k, v in got.items():
            if self._kinds[k] is PointKind.setpoint:
                self._held[k] = v

    async def _publish(self) -> None:
        if not self._normal():
            return   # stopped, hung, serving zeros or frozen (or going there or back)
        values = self.plant.values()
        values |= {p.id: float(self.alive) for p in self.mapping.of_kind(PointKind.alive_counter)}
        await self.server.publish(values)
        if self._command_local is not None:
            await self._command_local(local_thermostat(self.plant.building,
                                                       np.asarray(self.plant.current.theta_degc)))

    # --- faults -------------------------------------------------------------------------------
    def request(self, fault: Fault) -> None:
        """Ask for ``fault`` (``none``: back to normal) and return at once: the fault holds
        from now (nothing is published, the PLC reads nothing where the field is gone), the
        field server's change (a stop, a restart: seconds for an OPC UA server) goes on in a
        task, ``fault_state`` ``pending`` until it is done. Requests are applied in the order
        they came; the fault asked for last again changes nothing."""
        if fault is self.fault:
            return
        log.warning("vbuilding: fault %s → %s", self.fault.value, fault.value)
        self.fault = fault
        task = asyncio.get_running_loop().create_task(self._apply(fault),
                                                      name=f"vbuilding-fault-{fault.value}")
        self._changes.add(task)
        task.add_done_callback(self._changes.discard)

    async def inject(self, fault: Fault) -> None:
        """Switch to ``fault`` and wait until the field server has changed."""
        self.request(fault)
        while self._changes:
            await asyncio.gather(*self._changes)

    @property
    def fault_state(self) -> str:
        """``applied`` when the field server is as the last requested fault says, else
        ``pending``."""
        return "applied" if self._applied is self.fault and not self._changes else "pending"

    def _normal(self) -> bool:
        return self.fault is Fault.none and self._applied is Fault.none

    async def _apply(self, fault: Fault) -> None:
        """Change the field server from the applied fault to ``fault``. Under its own lock,
        not the plant's: the plant steps meanwhile, as a building does."""
        async with self._fault_lock:
            previous = self._applied
            if fault is previous:
                return
            serving = (Fault.none, Fault.freeze, Fault.zeros)
            if self.hang_server is not None:
                await self.hang_server.stop()
                self.hang_server = None
            if previous in serving and (fault not in serving or fault is Fault.zeros):
                await self.server.stop()
            if fault is Fault.zeros:   # a PLC restart: everything 0, enable cleared
                async with self._lock:
                    await self.server.zero()
                    self.alive = 0
                    self._held.clear()
                    self.plc.reset()
            if fault in serving and (previous not in serving or fault is Fault.zeros):
                await self.server.start()
            if fault is Fault.hang:   # BACnet/IP is UDP: a bound port that answers nothing
                hang = UdpHangServer if self.device.protocol is Protocol.bacnet_ip else HangServer
                self.hang_server = hang(self.host, self.device.port)
                await self.hang_server.start()
            self._applied = fault
            if self._normal():
                async with self._lock:
                    await self._publish()

    def state(self) -> BuildingState:
        m = self.plant.current
        return BuildingState(
            step=m.step, time_utc=m.time_utc, mode=self.plc.mode(), reason=self.plc.reason,
            fault=self.fault, fault_state=self.fault_state, enable=self.plc.enable, heartbeat=self.plc.heartbeat,
            heartbeat_age_s=self.plc.heartbeat_age_s(), alive_counter=self.alive,
            steps_ems=self.steps_ems, steps_local=self.steps_local, port=self.device.port,
            protocol=self.device.protocol.value, speed=self.clock.speed,
            theta_degc=list(m.theta_degc),
            field_bus=self._field_state() if self._field_state is not None else {})


class BuildingThread:
    """A :class:`VirtualBuilding` in a background thread with its own event loop (tests)."""

    def __init__(self, make: Callable[[], VirtualBuilding]) -> None:
        self._make = make
        self.loop = asyncio.new_event_loop()
        self.building: VirtualBuilding | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, name="vbuilding", daemon=True)

    def _main(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._serve())
        except BaseException as exc:   # reported to the starting thread
            self._error = exc
            self._ready.set()
        finally:
            self.loop.close()

    async def _serve(self) -> None:
        self.building = self._make()
        await self.building.start()
        self._ready.set()
        await self.building.run()

    def start(self, timeout_s: float = 180.0) -> BuildingThread:   # a busy machine: generous
        self.thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError("the virtual building did not start")
        if self._error is not None:
            raise self._error
        return self

    def call(self, coro: Any, timeout_s: float = 20.0) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def inject(self, fault: Fault | str) -> None:
        self.call(self._b.inject(Fault(fault)))

    def state(self) -> BuildingState:
        async def get() -> BuildingState:
            return self._b.state()

        state: BuildingState = self.call(get())
        return state

    @property
    def _b(self) -> VirtualBuilding:
        assert self.building is not None
        return self.building

    def stop(self, timeout_s: float = 20.0) -> None:
        if self.building is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.building.shutdown)
        self.thread.join(timeout_s)

    def __enter__(self) -> BuildingThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
