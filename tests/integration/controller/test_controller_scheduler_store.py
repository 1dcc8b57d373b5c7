"""The wall-clock scheduler against the real datastore: a failed cycle leaves a gap in the
run's steps, and the scheduler counts that step missed once — not again at every later cycle
(the datastore's ``last_step`` stays before a gap; the scheduler reads ``latest_step``)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.controller.adapters import RecorderAdapter
from services.controller.cycle import Controller
from services.controller.fakes import FakeGateway
from services.controller.scheduler import CycleScheduler
from services.controller.solving import OcpPool
from services.datastore.app import create_app
from services.datastore.settings import DatastoreSettings
from shared.building import Building
from shared.clients.datastore import DatastoreClient
from shared.schemas.gateway import Inputs

START = datetime(2024, 3, 1, tzinfo=UTC)
RUN = "site-gap"


class FakeClock:
    def __init__(self, now: datetime) -> None:
        self.t = now

    def now(self) -> datetime:
        return self.t

    def wait(self, seconds: float, stop: threading.Event) -> bool:
        return True


@pytest.fixture
def store(tmp_path: Path) -> Iterator[DatastoreClient]:
    settings = DatastoreSettings(data_dir=tmp_path, database_url=None, db_schema=None,
                                 api_token=None)
    with TestClient(create_app(settings)) as tc:
        yield DatastoreClient(http=tc)


def _next_step(gw: FakeGateway, building: Building, clock: FakeClock) -> None:
    """Half an hour later: the building moved on, with its own control if nobody wrote."""
    if gw.step not in gw.inputs:
        nb, n = len(building.building_idx), building.n_zones
        gw.put_inputs("building", Inputs(step=gw.step, q_heat_kw=[0.0] * nb,
                                         q_cool_kw=[0.0] * n, p_bat_kw=0.0, p_chp_kw=0.0))
    gw.advance()
    clock.t += timedelta(minutes=30)


def test_a_failed_cycle_is_missed_once_not_at_every_later_step(
        store: DatastoreClient, building: Building, caplog: pytest.LogCaptureFixture) -> None:
    clock = FakeClock(START + timedelta(minutes=10))
    gw = FakeGateway(building, start_utc=START, simulation_id="building")
    ctl = Controller(building, gw, None, RecorderAdapter(store), pool=OcpPool(building),
                     horizon_steps=6)
    sched = CycleScheduler(ctl, run_id=RUN, simulation_id="building", start_utc=START,
                           clock=clock)
    assert sched.tick().ran is not None                       # step 0, the run created
    _next_step(gw, building, clock)
    gw.down = True                                            # step 1's cycle fails
    failed = sched.tick()
    assert failed.due_step == 1 and failed.ran is None and failed.error is not None
    gw.down = False
    _next_step(gw, building, clock)
    after_gap = sched.tick()
    assert after_gap.due_step == 2 and after_gap.ran is not None
    assert after_gap.skipped_steps == 1                       # step 1, counted once
    for k in (3, 4):
        _next_step(gw, building, clock)
        out = sched.tick()
        assert out.due_step == k and out.ran is not None and out.skipped_steps == 0
    assert sched.tick().ran is None                           # step 4 is recorded: no rerun
    status = store.run_status(RUN)
    assert status.last_step == 0                              # contiguous from the start
    assert status.latest_step == 4 and status.n_steps == 4
    assert [r.step for r in store.read_steps(RUN)] == [0, 2, 3, 4]
    missed = [r for r in caplog.records if "missed" in r.getMessage()]
    assert len(missed) == 1 and "1 step(s)" in missed[0].getMessage()
