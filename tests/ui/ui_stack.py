"""The ui tests' stack: every service and the ui as processes on free loopback ports, seeded.

Seeded with:

* ``RUN_LIVE`` — scenario S1 from 28 January 2023 (1 day of warm-up) driven for
  ``LIVE_STEPS`` steps, past the retraining at 1 February, and left running: its twin
  simulation stays at the next step, so the page has a live forecast and point qualities.
* ``RUN_YEAR`` — a year of synthetic step records (``services.datastore.synthetic``), for the
  history view's downsampling and its time to first render.
* a study report (``docs/study-quick``) copied to ``<data dir>/reports/study-quick``.
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

from services.datastore.synthetic import synthetic_steps
from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    SERVICE_ORDER,
    UI_SERVICE,
    ServiceHandles,
    ServiceSpec,
    free_ports,
    start_services,
    stop_services,
)
from shared.building import load_building
from shared.schemas.datastore import RunCreate

BUILDING = load_building()
TZ = ZoneInfo(BUILDING.site.timezone)
REPO = Path(__file__).resolve().parents[2]
DATASET = "synthetic-seed42"
# Half a day of warm-up, then 31 January .. 3 February 2023 (local); S1 trains at 1 February.
PERIOD = Period(datetime(2023, 1, 31, tzinfo=TZ), datetime(2023, 2, 3, tzinfo=TZ), 0.5,
                BUILDING.ocp.ts_s)
FEB_1_STEP = PERIOD.warmup_steps + 48
LIVE_STEPS = FEB_1_STEP + 12
TAG = "ui"
RUN_LIVE = RunOptions(seed=42, tag=TAG).run_id(RunSpec("S1", 2023, PERIOD, DATASET))
RUN_YEAR = "year-synthetic"
YEAR_STEPS = 365 * 48
STUDY = "study-quick"


@dataclass
class UiStack:
    handles: ServiceHandles
    settings: OrchestratorSettings
    clients: StackClients

    @property
    def token(self) -> str:
        return self.handles.api_token

    @property
    def ui_url(self) -> str:
        return self.handles.url(UI_SERVICE)


@contextlib.contextmanager
def seeded_stack(data_dir: Path) -> Iterator[UiStack]:
    settings = OrchestratorSettings(data_dir=data_dir, ready_timeout_s=180)
    names = (*SERVICE_ORDER, UI_SERVICE)
    specs = [ServiceSpec.default(n, p) for n, p in zip(names, free_ports(len(names)),
                                                         strict=True)]
    handles = start_services(settings, specs=specs)
    try:
        live = settings.model_copy(update={"api_token": handles.api_token,
                                           **handles.client_urls().model_dump()})
        clients = StackClients.from_settings(live)
        try:
            _seed(clients, data_dir)
            yield UiStack(handles, live, clients)
        finally:
            clients.close()
    finally:
        stop_services(handles)


def _seed(clients: StackClients, data_dir: Path) -> None:
    driver = RunDriver(clients, BUILDING, data_dir, options=RunOptions(seed=42, tag=TAG),
                       retry_timeout_s=60)
    driver.run(RunSpec("S1", 2023, PERIOD, DATASET), max_steps=LIVE_STEPS)
    steps = synthetic_steps(YEAR_STEPS, seed=7, horizon=None)
    clients.datastore.create_run(RunCreate(
        run_id=RUN_YEAR, scenario="S0", year=2023, dataset=DATASET,
        building_fingerprint=BUILDING.fingerprint(), code_version="synthetic"))
    clients.datastore.write_steps(RUN_YEAR, steps)
    shutil.copytree(REPO / "docs" / STUDY, data_dir / "reports" / STUDY)
