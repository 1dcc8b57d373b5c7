"""A study never degrades silently, and a retried training makes one version (issue 26, items
4 and 5): short S1 runs driven by the orchestrator's RunDriver against the real twin FMU,
controller, estimator and datastore apps in process.

The estimator the controller asks for ε̃ sits behind a switch that refuses connections for a
number of requests (an outage: "connection refused", as when its process is down); the
runner's own estimator client can lose the answer of a training (a read time-out while the
estimator goes on training). Three runs of the same scenario and seed:

* ``ref``: undisturbed;
* ``out``: the training's first answer lost, then the estimator down during a later step —
  strict (a study's default): its records are bit for bit those of ``ref``
  (:func:`services.orchestrator.study.records.result_digest`), one version was trained, and the retry sent the
  same ``Idempotency-Key``;
* ``deg``: the same outage with ``allow_degraded``: the steps degrade to ε̃ = 0 (as a
  building's would), are listed, and the run differs from ``ref`` from the first of them on.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import httpx
import pytest
from fastapi.testclient import TestClient

from services.controller.adapters import EstimatorAdapter, GatewayAdapter, RecorderAdapter
from services.controller.app import ControllerPorts
from services.controller.app import create_app as create_controller
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as create_datastore
from services.datastore.settings import DatastoreSettings
from services.estimator.app import EstimatorPorts
from services.estimator.app import create_app as create_estimator
from services.estimator.settings import EstimatorSettings
from services.orchestrator.run.runner import (
    GaveUpWaiting,
    RunDriver,
    RunOptions,
    StackClients,
    StepProgress,
    training_key,
)
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.study.datastore_io import degraded_steps
from services.orchestrator.study.records import result_digest
from services.twin.app import create_app as create_twin
from services.twin.settings import TwinSettings
from shared.building import Building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.schemas.datastore import StepRecord, TrainingQuery
from shared.schemas.estimator import IDEMPOTENCY_KEY_HEADER

DATASET = "synthetic-seed42"
OUTAGE_STEP = 76          # the step whose cycle finds the estimator down (after the training)
OUTAGE_REQUESTS = 5       # requests the estimator refuses (~5 s of the runner's back-off)


@dataclass
class Switch:
    """An HTTP session in front of the estimator that refuses ``down`` requests to come."""

    http: Any
    down: int = 0
    refused: int = 0

    def request(self, method: str, url: str, **kw: Any) -> Any:
        if self.down > 0:
            self.down -= 1
            self.refused += 1
            raise httpx.ConnectError("connection refused (the test's estimator outage)")
        return self.http.request(method, url, **kw)

    def get(self, url: str) -> Any:
        return self.request("GET", url)

    def close(self) -> None:
        pass


@dataclass
class LosesTrainingAnswer:
    """The runner's session to the estimator. When ``armed``, the first training request is
    sent on in a thread of its own and answered here by a read time-out at once (the
    estimator goes on training); the training is held (``source.release``) until the retry's
    request arrives, so the retry finds it still running. Every training's key is kept."""

    http: Any
    source: GatedTraining
    armed: bool = False
    keys: list[str] = field(default_factory=list)
    lost: list[threading.Thread] = field(default_factory=list)

    def request(self, method: str, url: str, **kw: Any) -> Any:
        if method == "POST" and url.endswith("/versions"):
            self.keys.append(kw["headers"][IDEMPOTENCY_KEY_HEADER])
            if self.armed:
                self.armed = False
                # an earlier run's training set the event: clear it, or the held training
                # would go on at once and finish before the retry (a race, not the test)
                self.source.release.clear()
                self.source.hold = True
                kw.pop("timeout", None)
                t = threading.Thread(target=self.http.request, args=(method, url), kwargs=kw)
                t.start()
                self.lost.append(t)
                raise httpx.ReadTimeout("Read timed out. (the test lost the answer)")
            self.source.release.set()
        kw.pop("timeout", None)   # the TestClient's own: nothing to wait for in process
        return self.http.request(method, url, **kw)

    def get(self, url: str) -> Any:
        return self.request("GET", url)

    def close(self) -> None:
        pass


class GatedTraining:
    """The estimator's training source (the datastore), counting reads; with ``hold`` the
    next read waits for ``release``."""

    def __init__(self, inner: DatastoreClient) -> None:
        self.inner = inner
        self.reads = 0
        self.hold = False
        self.release = threading.Event()

    def training_data(self, query: TrainingQuery) -> Any:
        self.reads += 1
        if self.hold:
            self.hold = False
            assert self.release.wait(120), "the retry never came"
        return self.inner.training_data(query)


@dataclass
class Stack:
    clients: StackClients
    outage: Switch
    runner_estimator: LosesTrainingAnswer
    training: GatedTraining
    datastore: DatastoreClient
    data_dir: Path


@pytest.fixture(scope="module")
def stack(building: Building, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("strict-run")
    with TestClient(create_twin(TwinSettings(data_dir=tmp, twin_engine="fmu"))) as twin_tc, \
            TestClient(create_datastore(DatastoreSettings(data_dir=tmp, database_url=None,
                                                          db_schema=None))) as ds_tc:
        twin, ds = TwinClient(http=twin_tc), DatastoreClient(http=ds_tc)
        training = GatedTraining(ds)
        with TestClient(create_estimator(EstimatorSettings(data_dir=tmp), ports=EstimatorPorts(
                building=building, training_source=training))) as est_tc:
            outage = Switch(est_tc)
            ports = ControllerPorts(building=building, gateway=GatewayAdapter(twin),
                                    estimator=EstimatorAdapter(EstimatorClient(http=outage)),
                                    recorder=RecorderAdapter(ds))
            with TestClient(create_controller(ControllerSettings(), ports=ports)) as ctl_tc:
                runner_est = LosesTrainingAnswer(est_tc, training)
                clients = StackClients(twin=twin, controller=ControllerClient(http=ctl_tc),
                                       estimator=EstimatorClient(http=runner_est), datastore=ds,
                                       train_timeout_s=600.0)
                yield Stack(clients, outage, runner_est, training, ds, tmp)


@pytest.fixture(scope="module")
def spec(building: Building) -> RunSpec:
    tz = ZoneInfo(building.site.timezone)
    # 12 h of warm-up, 31 January, then 6 h of February: S1 trains on its own January at
    # step 72 (1 February 00:00) and is compensated from then on
    period = Period(datetime(2023, 1, 31, tzinfo=tz), datetime(2023, 2, 1, 6, tzinfo=tz), 0.5,
                    building.ocp.ts_s)
    return RunSpec("S1", 2023, period, DATASET)


def _driver(stack: Stack, building: Building, tag: str, **kw: Any) -> RunDriver:
    return RunDriver(stack.clients, building, stack.data_dir,
                     options=RunOptions(seed=42, sensor_noise_sigma_k=0.0, tag=tag), **kw)


def _outage_at(stack: Stack, step: int, notes: list[StepProgress]):
    """A progress function that takes the estimator down once step ``step`` is next."""
    fired = []

    def progress(p: StepProgress) -> None:
        if p.note is not None:
            notes.append(p)
        elif p.step == step and not fired:
            fired.append(p.step)
            stack.outage.down = OUTAGE_REQUESTS

    return progress


def _records(ds: DatastoreClient, run_id: str, n: int) -> list[StepRecord]:
    records = ds.read_steps(run_id)
    assert [r.step for r in records] == list(range(n))   # every step once
    return records


@pytest.fixture(scope="module")
def reference(stack: Stack, building: Building, spec: RunSpec) -> list[StepRecord]:
    run = _driver(stack, building, "ref").run(spec)
    assert run.status.value == "finished"
    return _records(stack.datastore, run.run_id, spec.period.n_steps)


def test_an_outage_in_strict_mode_leaves_the_records_bit_identical(
        stack: Stack, building: Building, spec: RunSpec, reference: list[StepRecord]) -> None:
    notes: list[StepProgress] = []
    driver = _driver(stack, building, "out", progress=_outage_at(stack, OUTAGE_STEP, notes))
    run_id = driver.options.run_id(spec)
    reads_before, keys_before = stack.training.reads, len(stack.runner_estimator.keys)
    stack.runner_estimator.armed = True
    run = driver.run(spec)
    for t in stack.runner_estimator.lost:
        t.join(60)
    assert run.status.value == "finished"

    # the outage happened, was waited out in the same step, and is in the progress
    assert stack.outage.refused == OUTAGE_REQUESTS and stack.outage.down == 0
    assert notes and {p.step for p in notes} == {OUTAGE_STEP}
    assert all("waiting for the estimator" in (p.note or "") for p in notes)
    assert driver.degraded == {}
    assert degraded_steps(stack.datastore, [run_id]) == []

    # the lost training: its retry sent the same key, and one version was made, once
    keys = stack.runner_estimator.keys[keys_before:]
    req = driver._train_request(spec, run_id, 72, None)
    assert keys == [training_key(run_id, req)] * 2
    assert stack.training.reads - reads_before == 1
    assert [v.version for v in stack.clients.estimator.versions(run_id)] == [1]

    # every step's result is the undisturbed run's, bit for bit
    records = _records(stack.datastore, run_id, spec.period.n_steps)
    ref_id = _driver(stack, building, "ref").options.run_id(spec)
    differ = [k for k, (a, b) in enumerate(zip(records, reference, strict=True))
              if result_digest(a, run_id) != result_digest(b, ref_id)]
    assert differ == []
    assert {r.model_version for r in records[72:]} == {1}


def test_with_allow_degraded_the_outage_degrades_and_is_listed(
        stack: Stack, building: Building, spec: RunSpec, reference: list[StepRecord]) -> None:
    notes: list[StepProgress] = []
    driver = _driver(stack, building, "deg", allow_degraded=True,
                     progress=_outage_at(stack, OUTAGE_STEP, notes))
    run_id = driver.options.run_id(spec)
    stack.outage.refused = 0
    run = driver.run(spec)
    assert run.status.value == "finished" and notes == []
    # one refused prediction per cycle: that many steps degraded to ε̃ = 0, listed
    outage = list(range(OUTAGE_STEP, OUTAGE_STEP + OUTAGE_REQUESTS))
    assert sorted(s for _, s in driver.degraded) == outage
    listed = degraded_steps(stack.datastore, [run_id])
    assert [d.step for d in listed] == outage
    assert all(d.reasons[0].startswith("estimator_unavailable") for d in listed)
    records = _records(stack.datastore, run_id, spec.period.n_steps)
    assert all(r.eps_tilde_0 == [0.0] * building.n_zones for r in records[outage[0]:outage[-1] + 1])
    ref_id = _driver(stack, building, "ref").options.run_id(spec)
    first = next(k for k, (a, b) in enumerate(zip(records, reference, strict=True))
                 if result_digest(a, run_id) != result_digest(b, ref_id))
    assert first == OUTAGE_STEP


def test_a_step_that_waits_too_long_stops_the_run_and_it_resumes(
        stack: Stack, building: Building, spec: RunSpec, reference: list[StepRecord]) -> None:
    """Past the wait allowed, the run stops (resumable) with nothing degraded; resumed once
    the estimator is back, it ends with the undisturbed run's records."""
    driver = _driver(stack, building, "stop", retry_timeout_s=1.0,
                     progress=_outage_at(stack, OUTAGE_STEP, []))
    run_id = driver.options.run_id(spec)
    with pytest.raises(GaveUpWaiting, match="the estimator was unavailable"):
        driver.run(spec)
    stack.outage.down = 0
    assert stack.datastore.run_status(run_id).last_step == OUTAGE_STEP - 1
    run = _driver(stack, building, "stop").run(spec)
    assert run.status.value == "finished"
    records = _records(stack.datastore, run_id, spec.period.n_steps)
    ref_id = _driver(stack, building, "ref").options.run_id(spec)
    assert [result_digest(r, run_id) for r in records] == \
        [result_digest(r, ref_id) for r in reference]
