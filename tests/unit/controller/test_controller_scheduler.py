"""Deployment mode: the wall-clock scheduler with a fake clock."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from services.controller.cycle import Controller
from services.controller.fakes import FakeGateway, FakeRecorder
from services.controller.scheduler import CycleScheduler
from services.controller.solving import OcpPool
from shared.building import load_building
from shared.errors import NotFound

START = datetime(2024, 3, 1, tzinfo=UTC)


class FakeClock:
    def __init__(self, now: datetime) -> None:
        self.t = now
        self.waits: list[float] = []

    def now(self) -> datetime:
        return self.t

    def wait(self, seconds: float, stop: threading.Event) -> bool:
        self.waits.append(seconds)
        return True   # one loop iteration per call in tests


class RealBuilding(FakeGateway):
    """A gateway whose step follows the wall clock, like a real building's."""

    def __init__(self, building, clock: FakeClock) -> None:
        super().__init__(building, start_utc=START, simulation_id="building")
        self.clock = clock

    def sync(self) -> None:
        due = int((self.clock.t - START).total_seconds() // 1800)
        while self.step < due:
            if self.step not in self.inputs:   # the controller was down: the plant holds still
                self.put_inputs("building", self._hold())
            self.advance()

    def _hold(self):
        from shared.schemas.gateway import Inputs
        return Inputs(step=self.step, q_heat_kw=[0.0] * 7, q_cool_kw=[0.0] * 9, p_bat_kw=0.0,
                      p_chp_kw=0.0)


@pytest.fixture
def setup():
    b = load_building()
    clock = FakeClock(START + timedelta(minutes=10))
    gw = RealBuilding(b, clock)
    rec = FakeRecorder()
    rec.add_run("live")
    ctl = Controller(b, gw, None, rec, pool=OcpPool(b), horizon_steps=6)
    sched = CycleScheduler(ctl, run_id="live", simulation_id="building", start_utc=START,
                           clock=clock)
    return b, clock, gw, rec, ctl, sched


def test_runs_once_per_step_on_the_wall_clock(setup) -> None:
    _, clock, gw, rec, _, sched = setup
    first = sched.tick()
    assert first.due_step == 0 and first.ran is not None
    assert sched.tick().ran is None          # same half hour: nothing new
    clock.t += timedelta(minutes=25)         # 00:35 → step 1
    gw.sync()
    second = sched.tick()
    assert second.due_step == 1 and second.ran is not None and second.skipped_steps == 0
    assert sorted(rec.steps["live"]) == [0, 1] and gw.put_calls == 2
    assert sched.next_boundary_s(clock.t) == pytest.approx(25 * 60)


def test_catches_up_after_a_restart(setup) -> None:
    b, clock, gw, rec, _, sched = setup
    sched.tick()
    clock.t += timedelta(hours=2)            # down for four steps
    gw.sync()
    restarted = CycleScheduler(Controller(b, gw, None, rec, pool=OcpPool(b), horizon_steps=6),
                               run_id="live", simulation_id="building", start_utc=START,
                               clock=clock)
    out = restarted.tick()
    assert out.due_step == 4 and out.skipped_steps == 3 and out.ran is not None
    assert sorted(rec.steps["live"]) == [0, 4]
    assert restarted.tick().ran is None


def test_never_two_cycles_for_the_same_step(setup) -> None:
    _, _, gw, rec, _, sched = setup
    results = []
    threads = [threading.Thread(target=lambda: results.append(sched.tick())) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert rec.writes == 1 and gw.put_calls == 1
    assert sum(r.ran is not None for r in results) == 1


def test_gateway_down_is_retried_not_fatal(setup) -> None:
    _, clock, gw, rec, _, sched = setup
    gw.down = True
    out = sched.tick()
    assert out.error is not None and out.error.startswith("unavailable")
    sched.run_forever()                      # one iteration with the fake clock
    assert clock.waits[-1] == pytest.approx(60.0)
    gw.down = False
    assert sched.tick().ran is not None and rec.writes == 1
    assert np.isfinite(rec.steps["live"][0].objective)


def test_offset_runs_the_cycle_after_the_boundary(setup) -> None:
    _, clock, _, rec, ctl, _ = setup
    sched = CycleScheduler(ctl, run_id="live", simulation_id="building", start_utc=START,
                           clock=clock, offset_s=15 * 60)
    assert sched.tick().due_step == -1 and rec.writes == 0     # 00:10 < 00:15
    assert sched.next_boundary_s(clock.t) == pytest.approx(5 * 60)
    clock.t += timedelta(minutes=5)
    assert sched.tick().ran is not None and rec.writes == 1
    with pytest.raises(ValueError):
        CycleScheduler(ctl, run_id="live", simulation_id="building", start_utc=START,
                       clock=clock, offset_s=1800)


def test_a_missing_run_is_an_error_outcome_not_a_dead_thread(setup) -> None:
    _, _, _, rec, ctl, _ = setup
    sched = CycleScheduler(ctl, run_id="nope", simulation_id="building", start_utc=START,
                           clock=setup[1])
    rec.last_step = lambda run_id: (_ for _ in ()).throw(NotFound(f"no run {run_id!r}"))
    out = sched.tick()
    assert out.ran is None and out.error is not None and out.error.startswith("not_found")


def test_the_site_clock_drives_it_in_simulated_time() -> None:
    from shared.clock import SiteClock

    b = load_building()
    clock = SiteClock.accelerated(1800.0, START + timedelta(minutes=10))
    gw = FakeGateway(b, start_utc=START, simulation_id="building")
    rec = FakeRecorder()
    rec.add_run("live")
    sched = CycleScheduler(Controller(b, gw, None, rec, pool=OcpPool(b), horizon_steps=6),
                           run_id="live", simulation_id="building", start_utc=START, clock=clock)
    assert clock.wall_epoch_utc is not None
    now = clock.to_sim(clock.wall_epoch_utc)  # the clock's reading when it was made: 00:10
    assert sched.due_step(now) == 0
    left = sched.next_boundary_s(now)
    assert left == pytest.approx(20 * 60.0)
    stop = threading.Event()
    t0 = time.monotonic()
    clock.wait(left, stop)                     # simulated seconds, waited 1800× faster
    waited = time.monotonic() - t0
    assert waited >= left / 1800.0 - 0.01      # never sooner (a busy machine: later)
    assert sched.due_step(clock.now()) >= 1
