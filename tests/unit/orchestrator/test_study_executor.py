"""The study executor: dependency order, a worker limit, and a clean stop on an interrupt."""

from __future__ import annotations

import os
import signal
import threading
import time
from datetime import UTC, datetime

import pytest

from services.orchestrator.cli.run_cli import study_notes
from services.orchestrator.run.scenarios import RunSpec, quick_period
from services.orchestrator.study.study import run_all
from shared.building import load_building
from shared.schemas.datastore import Run, RunStatus

BLOCK_S = 120.0   # longest a fake run waits for what it waits for (never reached)


def _run(spec: RunSpec, status: RunStatus = RunStatus.finished) -> Run:
    return Run(run_id=f"{spec.scenario}-{spec.year}", scenario=spec.scenario, year=spec.year,
               dataset="d", building_fingerprint="f", code_version="0", status=status,
               created_utc=datetime(2026, 1, 1, tzinfo=UTC))


class FakeDriver:
    def __init__(self, log: list[tuple[str, str]], lock: threading.Lock, active: list[int],
                 stop: threading.Event, block: bool = False,
                 together: threading.Event | None = None) -> None:
        self.log, self.lock, self.active, self.stop, self.block = log, lock, active, stop, block
        self.together = together or threading.Event()   # set once two runs are active
        self.steps_run = 0

    def run(self, spec: RunSpec) -> Run:
        with self.lock:
            self.active[0] += 1
            self.active[1] = max(self.active[1], self.active[0])
            if self.active[0] >= 2:
                self.together.set()
            self.log.append(("start", spec.scenario))
        if self.block:
            self.stop.wait(BLOCK_S)
            status = RunStatus.running if self.stop.is_set() else RunStatus.finished
        else:
            # until two runs were active at once (the worker limit lets them): no sleep that
            # assumes the second thread starts within it
            self.together.wait(BLOCK_S)
            status = RunStatus.finished
            self.steps_run = 0 if spec.scenario == "S9" else 48   # S9 had finished before
        with self.lock:
            self.active[0] -= 1
            self.log.append(("end", spec.scenario))
        return _run(spec, status)


def test_needs_finish_first_and_workers_limit_parallelism() -> None:
    p = quick_period(2023, load_building())
    specs = [RunSpec("S0", 2022, p), RunSpec("S1", 2023, p), RunSpec("S4", 2023, p, needs=(("S0", 2022),)),
             RunSpec("S9", 2023, p)]
    log: list[tuple[str, str]] = []
    lock, active = threading.Lock(), [0, 0]
    together = threading.Event()
    out = run_all(specs, lambda stop, _spec: FakeDriver(log, lock, active, stop,
                                                        together=together), workers=2)
    assert set(out.runs) == {s.uid for s in specs}
    assert active[1] == 2
    assert log.index(("end", "S0")) < log.index(("start", "S4"))
    assert out.run_steps == {"S0-2022": 48, "S1-2023": 48, "S4-2023": 48, "S9-2023": 0}
    notes = study_notes(out, workers=2)
    assert notes[0].startswith(f"wall time of the runs: {out.wall_time_s:.0f} s with 2 workers, "
                               "144 steps driven (")
    assert "S4-2023: 0 s, 48 steps" in notes and "S9-2023: finished before, reused" in notes


def test_interrupt_stops_the_runs_and_reraises() -> None:
    p = quick_period(2023, load_building())
    specs = [RunSpec("S0", 2022, p), RunSpec("S0", 2023, p)]
    log: list[tuple[str, str]] = []
    lock, active = threading.Lock(), [0, 0]
    seen: list[threading.Event] = []

    def make(stop: threading.Event, _spec: RunSpec) -> FakeDriver:
        seen.append(stop)
        return FakeDriver(log, lock, active, stop, block=True)

    def interrupt(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt   # what `ems study` does on SIGTERM (run_cli._interrupt)

    old = signal.signal(signal.SIGUSR1, interrupt)
    threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGUSR1)).start()
    t0 = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            run_all(specs, make, workers=2)
    finally:
        signal.signal(signal.SIGUSR1, old)
    # the blocked runs returned once told to stop, not when their block ran out
    assert time.monotonic() - t0 < BLOCK_S / 2
    assert seen and all(s.is_set() for s in seen)
    assert log.count(("end", "S0")) == 2 and active[0] == 0
