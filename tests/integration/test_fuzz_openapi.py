"""Schemathesis against every service's real app, in-process (DESIGN §10, issue #11).

Each test loads the service's OpenAPI document through the ASGI transport of schemathesis's
Python API and runs its engine (the phases and checks ``schemathesis run`` runs: examples,
coverage, fuzzing and stateful) with the bearer token, a fixed seed and deterministic
generation. Every check schemathesis has is on (``--checks all``); two have their expected
statuses widened, each for a stated reason (:data:`CHECK_SETTINGS`, :data:`SEMANTIC_RULES`).
The test fails on any failed check — no server error and no response-schema violation
among them — and prints the figures per service.

The controller is wired to the real twin, estimator and datastore apps (in-process clients);
the estimator trains from the real datastore app. Nothing listens on a port.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi import FastAPI
from fastapi.testclient import TestClient
from schemathesis.engine import events, from_schema
from schemathesis.python import asgi

from services.controller.adapters import EstimatorAdapter, GatewayAdapter, RecorderAdapter
from services.controller.app import ControllerPorts
from services.controller.app import create_app as controller_app
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as datastore_app
from services.datastore.settings import DatastoreSettings
from services.estimator.app import EstimatorPorts
from services.estimator.app import create_app as estimator_app
from services.estimator.settings import EstimatorSettings
from services.twin.app import create_app as twin_app
from services.twin.settings import TwinSettings
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient

TOKEN = "fuzz-token"
SEED = 20261215
MAX_EXAMPLES = 20
"""Hypothesis examples per operation and phase: the four services in about 75 s here."""

CHECK_SETTINGS: dict[str, dict[str, Any]] = {
    # A body over EMS_MAX_BODY_BYTES is refused with 413 before it is parsed: a rejection,
    # which schemathesis's default list for schema-violating data lacks.
    "negative_data_rejection": {"expected-statuses": [
        "400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428", "429"]},
}

SEMANTIC_RULES: dict[str, str] = {
    # operation → the rule beyond what OpenAPI 3.1 can say, which answers a schema-valid
    # request 422 (positive_data_acceptance would otherwise count it as wrongly rejected)
    "GET /runs/{run_id}/steps": "end_step ≥ start_step and end_utc ≥ start_utc",
    "GET /runs/{run_id}/columns": "end_step ≥ start_step and end_utc ≥ start_utc",
    "POST /training-data": "an IANA time zone; last_months needs as_of_utc or end_utc",
    "POST /models/{name}/versions": "every selection must hold training rows (empty_selection)",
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
    seconds: float = 0.0

    def count(self, check: str) -> int:
        return sum(n for (_, name, _), n in self.failures.items() if name == check)

    def summary(self) -> str:
        return (f"{self.service}: {self.cases} cases over {len(self.operations)} operations in "
                f"{self.seconds:.1f} s; server errors {self.count('not_a_server_error')}, "
                f"response-schema violations {self.count('response_schema_conformance')}, "
                f"failed checks {sum(self.failures.values())}; statuses "
                f"{dict(sorted(self.statuses.items()))}; checks run: "
                f"{', '.join(sorted(self.checks_run))}")

    def report(self) -> str:
        lines = [self.summary(), *self.errors]
        for key, n in sorted(self.failures.items(), key=str):
            lines.append(f"  {n} × {key}\n      {self.examples[key][:600]}")
        return "\n".join(lines)


def _config() -> schemathesis.Config:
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
        "operations": operations,
    })


def fuzz(service: str, app: FastAPI) -> FuzzResult:
    """Run schemathesis's engine against ``app`` in-process; collect what it found."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=_config())
    result = FuzzResult(service)
    t0 = time.perf_counter()
    try:
        _collect(from_schema(schema).execute(), result)
    finally:
        asgi.shutdown_lifespans()   # the app's lifespan ran for the fuzzing only
    result.seconds = time.perf_counter() - t0
    return result


def _collect(stream: Iterable[events.EngineEvent], result: FuzzResult) -> None:
    for event in stream:
        if isinstance(event, events.ScenarioFinished):
            result.cases += len(event.recorder.cases)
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
    app = datastore_app(DatastoreSettings(data_dir=data_dir / "ds", api_token=TOKEN))
    (data_dir / "ds").mkdir(exist_ok=True)
    with TestClient(app) as tc:
        yield tc


def _twin(data_dir: Path) -> FastAPI:
    return twin_app(TwinSettings(data_dir=data_dir / "twin", api_token=TOKEN))


def _estimator(data_dir: Path, datastore: TestClient) -> FastAPI:
    return estimator_app(EstimatorSettings(data_dir=data_dir / "est", api_token=TOKEN),
                         ports=EstimatorPorts(building=load_building(), training_source=DatastoreClient(
                             http=datastore, token=TOKEN)))


@pytest.fixture(scope="module")
def peers(data_dir: Path, datastore_client: TestClient) -> Iterator[ControllerPorts]:
    """The controller's real neighbours, in-process."""
    with TestClient(_twin(data_dir)) as twin, \
            TestClient(_estimator(data_dir, datastore_client)) as est:
        yield ControllerPorts(
            building=load_building(),
            gateway=GatewayAdapter(TwinClient(http=twin, token=TOKEN)),
            estimator=EstimatorAdapter(EstimatorClient(http=est, token=TOKEN)),
            recorder=RecorderAdapter(DatastoreClient(http=datastore_client, token=TOKEN)))


def _check(result: FuzzResult) -> None:
    print("\n" + result.summary())
    assert result.cases > 0 and not result.errors, result.report()
    assert result.count("not_a_server_error") == 0, result.report()
    assert result.count("response_schema_conformance") == 0, result.report()
    assert not result.failures, result.report()


pytestmark = pytest.mark.slow   # about 75 s for the four; in the default selection


def test_fuzz_datastore(data_dir: Path, datastore_client: TestClient) -> None:
    (data_dir / "ds").mkdir(exist_ok=True)
    app = datastore_app(DatastoreSettings(data_dir=data_dir / "ds", api_token=TOKEN))
    _check(fuzz("datastore", app))


def test_fuzz_estimator(data_dir: Path, datastore_client: TestClient) -> None:
    _check(fuzz("estimator", _estimator(data_dir, datastore_client)))


def test_fuzz_twin(data_dir: Path) -> None:
    _check(fuzz("twin", _twin(data_dir)))


def test_fuzz_controller(data_dir: Path, peers: ControllerPorts) -> None:
    app = controller_app(ControllerSettings(data_dir=data_dir / "ctl", api_token=TOKEN),
                         ports=peers)
    _check(fuzz("controller", app))
