"""Deployment mode (DESIGN §8): the control cycle on the wall clock, every T_s.

The due step is ``floor((now − start − offset) / T_s)``: a cycle runs ``offset_s`` after its
step boundary (``EMS_SCHEDULE_OFFSET_S``; the gateway reads the field meanwhile). The clock is
the site clock (``shared/clock.py``): the wall clock at a site, an accelerated one in front of
a virtual building — ``now`` and ``wait`` are then in simulated time. After a restart the scheduler reads the last
recorded step from the datastore and runs the step that is due now — a real gateway only
measures the present, so steps missed while down (or whose cycle failed) cannot be replayed;
they are counted and logged as skipped, once: the last recorded step is the highest one, past
any gap. The run is created in the datastore on the first tick if it does not exist
(scenario ``site``). Two cycles for the same step never run: one lock in this process, the
datastore's last step, and the controller's replay of an already recorded step.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Protocol

from services.controller.cycle import Controller
from shared.errors import EmsError
from shared.schemas.controller import CycleRequest, CycleResult

log = logging.getLogger("resems.controller.scheduler")


class Clock(Protocol):
    def now(self) -> datetime: ...

    def wait(self, seconds: float, stop: threading.Event) -> bool:
        """Sleep up to ``seconds``; True if ``stop`` was set meanwhile."""
        ...


class SystemClock:
    def now(self) -> datetime:
        return datetime.now(UTC)

    def wait(self, seconds: float, stop: threading.Event) -> bool:
        return stop.wait(max(seconds, 0.0))


@dataclass
class TickOutcome:
    due_step: int
    ran: CycleResult | None
    skipped_steps: int
    error: str | None = None


class CycleScheduler:
    def __init__(
        self,
        controller: Controller,
        *,
        run_id: str,
        simulation_id: str,
        start_utc: datetime,
        clock: Clock | None = None,
        model_name: str | None = None,
        model_alias: str | None = None,
        retry_s: float = 60.0,
        offset_s: float = 0.0,
    ) -> None:
        if start_utc.tzinfo is None:
            raise ValueError("start_utc must be timezone-aware")
        self.controller = controller
        self.run_id = run_id
        self.simulation_id = simulation_id
        self.start_utc = start_utc.astimezone(UTC)
        self.clock = clock or SystemClock()
        self.model_name = model_name
        self.model_alias = model_alias if model_name else None
        self.retry_s = retry_s
        self.step_s = controller.building.ocp.ts_s
        if not 0 <= offset_s < self.step_s:
            raise ValueError(f"offset_s must lie in [0, {self.step_s}) s")
        self.offset_s = offset_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._run_checked = False

    def due_step(self, now: datetime) -> int:
        return int(((now - self.start_utc).total_seconds() - self.offset_s) // self.step_s)

    def next_boundary_s(self, now: datetime) -> float:
        """Seconds from ``now`` to the next cycle time (a step's start plus the offset)."""
        elapsed = (now - self.start_utc).total_seconds() - self.offset_s
        return self.step_s * (elapsed // self.step_s + 1) - elapsed

    def tick(self) -> TickOutcome:
        """Run the due cycle if it is not recorded yet (non-blocking if a tick is running)."""
        now = self.clock.now()
        due = self.due_step(now)
        if not self._lock.acquire(blocking=False):
            return TickOutcome(due, None, 0, "a cycle is already running")
        try:
            if due < 0:
                return TickOutcome(due, None, 0)
            recorder = self.controller.recorder
            try:
                self._ensure_run()
                last = recorder.last_step(self.run_id) if recorder is not None else None
            except EmsError as exc:   # datastore down, or the run not created yet
                log.error("scheduled cycle %d: the run's last step is unknown: %s", due, exc)
                return TickOutcome(due, None, 0, f"{exc.code.value}: {exc.detail}")
            if last is not None and last >= due:
                return TickOutcome(due, None, 0)
            # steps after the last recorded one that were not run (down, or a failed cycle);
            # counted once: the recorder's last step is the highest recorded, past any gap
            skipped = due - (0 if last is None else last + 1)
            if skipped > 0:
                log.warning("run %s: %d step(s) missed since the last recorded one; running "
                            "step %d", self.run_id, skipped, due)
            req = CycleRequest(run_id=self.run_id, simulation_id=self.simulation_id, step=due,
                               model_name=self.model_name, model_alias=self.model_alias)
            try:
                result = self.controller.run_cycle(req)
            except EmsError as exc:
                log.error("scheduled cycle %d failed: %s", due, exc)
                return TickOutcome(due, None, skipped, f"{exc.code.value}: {exc.detail}")
            return TickOutcome(due, result, skipped)
        finally:
            self._lock.release()

    def _ensure_run(self) -> None:
        """Create the scheduled run in the datastore on the first tick if it does not exist."""
        recorder = self.controller.recorder
        if self._run_checked or recorder is None:
            return
        if recorder.get_run(self.run_id) is None and hasattr(recorder, "create_run"):
            from shared.schemas.datastore import RunCreate
            from shared.version import code_version

            b = self.controller.building
            recorder.create_run(RunCreate(
                run_id=self.run_id, scenario="site", year=self.start_utc.year,
                dataset="site", building_fingerprint=b.fingerprint(), code_version=code_version(),
                config={"kind": "scheduled", "start_utc": self.start_utc.isoformat(),
                        "simulation_id": self.simulation_id}))
            log.info("created run %s in the datastore", self.run_id)
        self._run_checked = True

    def run_forever(self) -> None:
        while not self._stop.is_set():
            out = self.tick()
            now = self.clock.now()
            wait = self.next_boundary_s(now)
            if out.error is not None:
                wait = min(wait, self.retry_s)
            if self.clock.wait(wait, self._stop):
                return

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run_forever, name="cycle-scheduler",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)


