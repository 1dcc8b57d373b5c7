"""Schemathesis against every service's real app, in-process (DESIGN §10, issues #11, #26).

Each test loads the service's OpenAPI document through the ASGI transport of schemathesis's
Python API and runs its engine — every phase ``schemathesis run`` runs: examples, coverage,
fuzzing and stateful (links inferred from the documents) — with the bearer token, a fixed seed
and deterministic generation. Every check schemathesis has is on (``--checks all``); two have
their expected statuses widened, each for a stated reason (:data:`CHECK_SETTINGS`,
:data:`SEMANTIC_RULES`). The test fails on any failed check — no server error and no
response-schema violation among them — or when the stateful phase did not run, and prints the
figures per service (``-s``).

The six apps of :mod:`fuzz_apps`: the controller and the ui are wired to the real twin,
estimator and datastore apps, the estimator trains from the real datastore app, the gateway
reads an in-memory field. Nothing listens on a port. ``test_fuzz_replay.py`` replays what an
earlier run of the fuzzer found.
"""

from __future__ import annotations

import collections
import shutil
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import fuzz_apps
import pytest
import schemathesis
from fastapi import FastAPI
from fastapi.testclient import TestClient
from schemathesis.engine import events, from_schema
from schemathesis.python import asgi

from services.datastore.synthetic import synthetic_steps
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.schemas.datastore import RunCreate

TOKEN = fuzz_apps.TOKEN
SEED = 20261215
MAX_EXAMPLES = 6
"""Hypothesis examples per operation in the fuzzing and stateful phases; the coverage phase,
~90 % of the cases, makes every case the schema defines whatever this is. 6 keeps the six
services within the time the four took with 20 (issue 26: ~3 min wall, 71 s CPU against
3 min, 64 s, at a load average of 7 on two cores)."""
UI_RUN = "ui-seeded"
"""A run the ui's run_id parameters name most of the time: its reads reach real records."""
REPO = Path(__file__).resolve().parents[2]

CHECK_SETTINGS: dict[str, dict[str, Any]] = {
    # A body over EMS_MAX_BODY_BYTES is refused with 413 before it is parsed: a rejection,
    # which schemathesis's default list for schema-violating data lacks.
    "negative_data_rejection": {"expected-statuses": [
        "400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428", "429"]},
}

SEMANTIC_RULES: dict[str, str] = {
    # operation → the rule beyond what OpenAPI 3.1 can say, which answers a schema-valid
    # request 422 (positive_data_acceptance would otherwise count it as wrongly rejected)
    "POST /runs": "config.sim_start_utc within the run's year ± 1",
    "GET /runs/{run_id}/steps": "end_step ≥ start_step and end_utc ≥ start_utc",
    "GET /runs/{run_id}/columns": "end_step ≥ start_step and end_utc ≥ start_utc",
    "POST /training-data": "an IANA time zone; last_months needs as_of_utc or end_utc, and its "
                           "window must not start before 1900",
    "POST /models/{name}/versions": "every selection must hold training rows (empty_selection); "
                                    "a last_months window must not start before 1900",
    "POST /predict": "the features must have the columns of the model's regressors",
    "POST /simulations": "the data set must exist and cover start_utc (a step boundary)",
    "POST /simulations/from-snapshot": "a snapshot this twin wrote (building, engine, sha256)",
    "PUT /simulations/{sim_id}/state": "a snapshot this twin wrote (building, engine, sha256)",
    "PUT /simulations/{sim_id}/inputs": "one set-point per zone, within GET /points' bounds",
    "GET /simulations/{sim_id}/forecast": "the horizon must end within the data set",
    "POST /simulations/{sim_id}/residual-oracle": "as many heating as cooling rows, each one "
                                                  "per zone within GET /points' bounds",
    "POST /solve": "one temperature per zone of the building, battery within its limits",
    "POST /cycles": "model_alias or model_version, not both, and only with a model_name; "
                    "no model_name with eps_source oracle",
    "GET /api/history": "end_utc ≥ start_utc; last_hours not with start_utc",
    "GET /api/history.csv": "end_utc ≥ start_utc; last_hours not with start_utc; "
                            "resolution=full over at most EMS_UI_CSV_MAX_ROWS steps",
    "GET /trends": "end > start",
    "GET /trends.csv": "end > start, at most EMS_TREND_CSV_MAX_DAYS (31) days apart",
}
POSITIVE_ACCEPTED = ["2xx", "3xx", "401", "403", "404", "409", "410", "429"]


@dataclass
class FuzzResult:
    service: str
    cases: int = 0
    operations: set[str] = field(default_factory=set)
    statuses: collections.Counter[int] = field(default_factory=collections.Counter)
    failures: collections.Counter[tuple[str, str, str]] = field(
        default_factory=collections.Counter)
    examples: dict[tuple[str, str, str], str] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    checks_run: set[str] = field(default_factory=set)
    phases: dict[str, str] = field(default_factory=dict)          # phase → its status
    phase_cases: collections.Counter[str] = field(default_factory=collections.Counter)
    seconds: float = 0.0
    cpu_seconds: float = 0.0

    def count(self, check: str) -> int:
        return sum(n for (_, name, _), n in self.failures.items() if name == check)

    def summary(self) -> str:
        phases = ", ".join(f"{p} {self.phase_cases[p]} ({s})" for p, s in self.phases.items()
                           if p in ("examples", "coverage", "fuzzing", "stateful"))
        return (f"{self.service}: {self.cases} cases over {len(self.operations)} operations in "
                f"{self.seconds:.1f} s ({self.cpu_seconds:.1f} s CPU); phases: {phases}; "
                f"server errors {self.count('not_a_server_error')}, "
                f"response-schema violations {self.count('response_schema_conformance')}, "
                f"failed checks {sum(self.failures.values())}; statuses "
                f"{dict(sorted(self.statuses.items()))}; checks run: "
                f"{', '.join(sorted(self.checks_run))}")

    def report(self) -> str:
        lines = [self.summary(), *self.errors]
        for key, n in sorted(self.failures.items(), key=str):
            lines.append(f"  {n} × {key}\n      {self.examples[key][:600]}")
        return "\n".join(lines)


def _config(extra: dict[str, Any] | None = None) -> schemathesis.Config:
    operations = [
        {"include-name": name,
         "checks": {"positive_data_acceptance": {"expected-statuses": [*POSITIVE_ACCEPTED,
                                                                        "422"]}}}
        for name in SEMANTIC_RULES
    ]
    return schemathesis.Config.from_dict({
        "seed": SEED,
        "headers": {"Authorization": f"Bearer {TOKEN}"},
        "generation": {"max-examples": MAX_EXAMPLES, "deterministic": True,
                       "database": "none"},
        "checks": {"positive_data_acceptance": {"expected-statuses": POSITIVE_ACCEPTED},
                   **CHECK_SETTINGS},
        **(extra or {}),
        "operations": [*operations, *(extra or {}).get("operations", [])],
    })


def fuzz(service: str, app: FastAPI, extra: dict[str, Any] | None = None) -> FuzzResult:
    """Run schemathesis's engine against ``app`` in-process; collect what it found."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=_config(extra),
                                            headers={"Authorization": f"Bearer {TOKEN}"})
    result = FuzzResult(service)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        _collect(from_schema(schema).execute(), result)
    finally:
        asgi.shutdown_lifespans()   # the app's lifespan ran for the fuzzing only
    result.seconds = time.perf_counter() - t0
    result.cpu_seconds = time.process_time() - c0
    return result


def _collect(stream: Iterable[events.EngineEvent], result: FuzzResult) -> None:
    for event in stream:
        if isinstance(event, events.PhaseFinished):
            result.phases[event.phase.name.value] = event.status.value
        elif isinstance(event, events.ScenarioFinished):
            result.cases += len(event.recorder.cases)
            result.phase_cases[event.phase.value] += len(event.recorder.cases)
            for interaction in event.recorder.interactions.values():
                if interaction.response is not None:
                    result.statuses[interaction.response.status_code] += 1
            if event.label:
                result.operations.add(event.label)
            for case_id, checks in event.recorder.checks.items():
                answer = event.recorder.interactions.get(case_id)
                text = "" if answer is None or answer.response is None else (
                    f" → {answer.response.status_code} {answer.response.content[:300]!r}")
                for check in checks:
                    result.checks_run.add(check.name)
                    if check.status.value != "failure":
                        continue
                    info = check.failure_info
                    key = (str(event.label), check.name, info.failure.title if info else "")
                    result.failures[key] += 1
                    if info is not None:
                        result.examples.setdefault(
                            key, f"{info.failure.message}{text} | {info.code_sample}")
        elif isinstance(event, events.NonFatalError):
            result.errors.append(f"error in {event.label}: {event.value!r}")
        elif isinstance(event, events.FatalError):
            result.errors.append(f"fatal: {event.exception!r}")


# ----------------------------------------------------------------------------- the apps


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(scope="module")
def datastore_client(data_dir: Path) -> Iterator[TestClient]:
    """A second datastore app on the same database, for the services that call it."""
    with TestClient(fuzz_apps.datastore(data_dir)) as tc:
        yield tc


@pytest.fixture(scope="module")
def twin_client(data_dir: Path) -> Iterator[TestClient]:
    with TestClient(fuzz_apps.twin(data_dir)) as tc:
        yield tc


@pytest.fixture(scope="module")
def estimator_client(data_dir: Path, datastore_client: TestClient) -> Iterator[TestClient]:
    with TestClient(fuzz_apps.estimator(data_dir, datastore_client)) as tc:
        yield tc


@pytest.fixture(scope="module")
def controller_client(data_dir: Path, twin_client: TestClient, estimator_client: TestClient,
                      datastore_client: TestClient) -> Iterator[TestClient]:
    ports = fuzz_apps.controller_ports(twin_client, estimator_client, datastore_client)
    with TestClient(fuzz_apps.controller(data_dir, ports)) as tc:
        yield tc


def _check(result: FuzzResult, *, stateful: bool = True) -> None:
    """``stateful``: the document has links to follow (a resource one operation creates and
    others use), so the stateful phase must have run."""
    print("\n" + result.summary())
    assert result.cases > 0 and not result.errors, result.report()
    assert result.count("not_a_server_error") == 0, result.report()
    assert result.count("response_schema_conformance") == 0, result.report()
    assert not result.failures, result.report()
    assert result.phases.get("stateful") == ("success" if stateful else "skip"), \
        result.report()


pytestmark = pytest.mark.slow   # about a minute for the six; in the default selection


def test_fuzz_datastore(data_dir: Path, datastore_client: TestClient) -> None:
    _check(fuzz("datastore", fuzz_apps.datastore(data_dir)))


def test_fuzz_estimator(data_dir: Path, datastore_client: TestClient) -> None:
    _check(fuzz("estimator", fuzz_apps.estimator(data_dir, datastore_client)))


def test_fuzz_twin(data_dir: Path) -> None:
    _check(fuzz("twin", fuzz_apps.twin(data_dir)))


def test_fuzz_controller(data_dir: Path, twin_client: TestClient, estimator_client: TestClient,
                         datastore_client: TestClient) -> None:
    ports = fuzz_apps.controller_ports(twin_client, estimator_client, datastore_client)
    # its operations create no resource: no links, no stateful phase
    _check(fuzz("controller", fuzz_apps.controller(data_dir, ports)), stateful=False)


def test_fuzz_gateway() -> None:
    """The building gateway on its site clock (a step per wall-clock second) over the
    in-memory field: reads, writes, advances that wait or answer 409, status, audit."""
    _check(fuzz("gateway", fuzz_apps.gateway()))


def test_fuzz_ui(data_dir: Path, datastore_client: TestClient, estimator_client: TestClient,
                 controller_client: TestClient, twin_client: TestClient) -> None:
    """The operator's page over the other apps, with a run of records and a study report to
    read; the event stream is left out (an open stream never ends: ``limit`` is tested in
    tests/ui/test_ui_api)."""
    ds = DatastoreClient(http=datastore_client, token=TOKEN)
    b = load_building()   # the same run and records again are no-ops
    ds.create_run(RunCreate(run_id=UI_RUN, scenario="S0", year=2023, dataset="synthetic",
                            building_fingerprint=b.fingerprint(), code_version="fuzz"))
    ds.write_steps(UI_RUN, synthetic_steps(96, seed=26, horizon=b.ocp.horizon_steps))
    reports = data_dir / "ui" / "reports" / "study-quick"
    if not reports.exists():
        shutil.copytree(REPO / "docs" / "study-quick", reports)
    app = fuzz_apps.ui(data_dir, datastore_tc=datastore_client, estimator_tc=estimator_client,
                       controller_tc=controller_client, twin_tc=twin_client)
    result = fuzz("ui", app, {
        "dictionaries": {"runs": {"values": [UI_RUN]}},
        "parameters": {"query.run_id": {"dictionary": "runs", "probability": 0.8}},
        "operations": [{"include-path": "/api/events", "enabled": False}],
    })
    assert "GET /api/plan" in result.operations and "GET /api/history" in result.operations
    assert "GET /api/events" not in result.operations
    _check(result)
