"""Bit-for-bit reproducible runs (issue 18): the same scenario, run alone and run beside other
runs, against a controller with two uvicorn workers that the runs' cycles reach in turn
(the orchestrator opens a connection per cycle), stores the same result in every step record —
across a retraining at the month boundary.

Before the fix this failed: PIQP kept state between solves (its answer moved at the 1e-10 level
with what the worker had solved before) and the OCP had equal-cost optima, so plans differed
from step 0 on, and the runs' trained models with them.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from datetime import datetime
from zoneinfo import ZoneInfo

import pytest

from services.orchestrator.run.runner import RunDriver, RunOptions
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    ServiceHandles,
)
from services.orchestrator.study.records import compare_runs
from shared.building import load_building

from e2e_stack import stack_clients, stack_on_free_ports  # isort: skip

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

BUILDING = load_building()
BERLIN = ZoneInfo(BUILDING.site.timezone)
TS_S = BUILDING.ocp.ts_s
DATASET = "synthetic-seed42"
# Half a day of warm-up, then 31 January .. 2 February 2023 (local): S1 trains at 1 February.
PERIOD = Period(datetime(2023, 1, 31, tzinfo=BERLIN), datetime(2023, 2, 2, tzinfo=BERLIN), 0.5,
                TS_S)
OTHER = Period(datetime(2023, 7, 10, tzinfo=BERLIN), datetime(2023, 7, 12, tzinfo=BERLIN), 0.5,
               TS_S)


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory, with_datasets) -> OrchestratorSettings:
    return OrchestratorSettings(data_dir=with_datasets(tmp_path_factory.mktemp("repro")),
                                ready_timeout_s=180,
                                controller_workers=2)


@pytest.fixture(scope="module")
def stack(settings: OrchestratorSettings) -> Iterator[ServiceHandles]:
    with stack_on_free_ports(settings) as handles:
        yield handles


def _run(settings: OrchestratorSettings, stack: ServiceHandles, spec: RunSpec, tag: str) -> str:
    clients = stack_clients(settings, stack)
    try:
        driver = RunDriver(clients, BUILDING, settings.data_dir,
                           options=RunOptions(seed=42, tag=tag), retry_timeout_s=60)
        run = driver.run(spec)
        assert run.status.value == "finished"
        return run.run_id
    finally:
        clients.close()


def test_a_run_beside_others_equals_the_run_alone(stack: ServiceHandles,
                                                  settings: OrchestratorSettings) -> None:
    s1, s0 = RunSpec("S1", 2023, PERIOD, DATASET), RunSpec("S0", 2023, PERIOD, DATASET)
    alone = [_run(settings, stack, s1, "alone"), _run(settings, stack, s0, "alone")]

    errors: list[BaseException] = []
    crowd: dict[str, str] = {}

    def drive(key: str, spec: RunSpec, tag: str) -> None:
        try:
            crowd[key] = _run(settings, stack, spec, tag)
        except BaseException as exc:   # re-raised below, in the test's thread
            errors.append(exc)

    threads = [threading.Thread(target=drive, args=a) for a in (
        ("S1", s1, "crowd"), ("S0", s0, "crowd"),
        ("other", RunSpec("S1", 2023, OTHER, DATASET), "other"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    assert not errors, errors
    clients = stack_clients(settings, stack)
    try:
        for run_a, run_b in zip(alone, (crowd["S1"], crowd["S0"]), strict=True):
            a = clients.datastore.read_steps(run_a)
            b = clients.datastore.read_steps(run_b)
            assert len(a) == PERIOD.n_steps
            cmp = compare_runs(a, b, run_a=run_a, run_b=run_b)
            assert cmp.identical, cmp.to_json()
        trained = [r.model_version for r in clients.datastore.read_steps(crowd["S1"])]
        assert trained[-1] == 1 and trained[0] is None   # the retraining happened in between
    finally:
        clients.close()
