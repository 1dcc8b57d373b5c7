"""A short S0 run on the real twin FMU, controller and datastore apps with scoped tokens only:
the run drives them with ``svc-runner``'s token (issue 28: the runner's own, not admin), the
controller writes its records with ``svc-controller``'s, and the request audit trail says
who created, started and finished the run and who wrote its steps."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from zoneinfo import ZoneInfo

import pytest
from fastapi.testclient import TestClient

from services.controller.adapters import GatewayAdapter, RecorderAdapter
from services.controller.app import ControllerPorts
from services.controller.app import create_app as create_controller
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as create_datastore
from services.datastore.settings import DatastoreSettings
from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.stack.principals import SERVICE_SCOPES, issue_service_tokens
from services.twin.app import create_app as create_twin
from services.twin.settings import TwinSettings
from shared.auth import TOKEN_STORE_NAME, Scope, create_token
from shared.building import Building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.errors import EmsError, ErrorCode
from shared.tokens import read_token_file

DATASET = "synthetic-seed42"
NOWHERE = "http://127.0.0.1:9"


def test_the_audit_trail_of_a_run_names_its_principals(building: Building, tmp_path: Path,
                                                       with_datasets) -> None:
    data_dir = with_datasets(tmp_path)
    store = data_dir / TOKEN_STORE_NAME
    env = issue_service_tokens(data_dir, ["controller", "runner"])
    runner_token = read_token_file(Path(env["runner"]["EMS_CLIENT_TOKEN_FILE"])).current
    ctl_token = read_token_file(Path(env["controller"]["EMS_CLIENT_TOKEN_FILE"])).current
    admin, _ = create_token(store, "t-admin", [Scope.ADMIN])
    auth = dict(data_dir=data_dir, token_store_file=store)
    with TestClient(create_twin(TwinSettings(**auth, twin_engine="fmu"))) as twin_tc, \
            TestClient(create_datastore(DatastoreSettings(**auth, database_url=None,
                                                          db_schema=None))) as ds_tc:
        ports = ControllerPorts(building=building,
                                gateway=GatewayAdapter(TwinClient(http=twin_tc, token=ctl_token)),
                                estimator=None,
                                recorder=RecorderAdapter(DatastoreClient(http=ds_tc,
                                                                         token=ctl_token)),
                                oracle=None)
        with TestClient(create_controller(ControllerSettings(**auth), ports=ports)) as ctl_tc:
            clients = StackClients(twin=TwinClient(http=twin_tc, token=runner_token),
                                   controller=ControllerClient(http=ctl_tc, token=runner_token),
                                   estimator=EstimatorClient(NOWHERE, token=runner_token),
                                   datastore=DatastoreClient(http=ds_tc, token=runner_token))
            driver = RunDriver(clients, building, data_dir,
                               options=RunOptions(seed=42, sensor_noise_sigma_k=0.0,
                                                  tag="audit-it"))
            tz = ZoneInfo(building.site.timezone)
            period = Period(datetime(2023, 1, 17, tzinfo=tz), datetime(2023, 1, 17, 6, tzinfo=tz),
                            0.125, building.ocp.ts_s)
            run = driver.run(RunSpec("S0", 2023, period, DATASET))
            assert run.status.value == "finished"
            # the runner's token does what a run does and no more: it reads no audit trail
            with pytest.raises(EmsError) as err:
                DatastoreClient(http=ds_tc, token=runner_token).read_request_audit()
            assert err.value.code is ErrorCode.FORBIDDEN
            twin_trail = twin_tc.app.state.audit_trail.recent()
            ctl_trail = ctl_tc.app.state.audit_trail.recent()
        ds_tc.app.state.audit_trail.flush(10.0)
        reader = DatastoreClient(http=ds_tc, token=admin)
        records = reader.read_request_audit(resource=run.run_id, limit=10_000).records
    made = [(r.principal, r.method, r.route, r.status) for r in records
            if r.route in ("/runs", "/runs/{run_id}")]
    # created (POST /runs names the run id it made), started, finished: all by the runner
    assert made[0] == ("svc-runner", "POST", "/runs", 201)
    assert made[1:] and all(m == ("svc-runner", "PATCH", "/runs/{run_id}", 200)
                            for m in made[1:])
    steps = [r for r in records if r.route == "/runs/{run_id}/steps"]
    assert steps and {(r.principal, r.method, r.status) for r in steps} == \
        {("svc-controller", "POST", 200)}
    assert records[-1].route == "/runs/{run_id}"       # the last word: finishing it
    assert {r.principal for r in twin_trail} <= {"svc-runner", "svc-controller"}
    assert any(r.principal == "svc-runner" and r.route == "/simulations" for r in twin_trail)
    assert {(r.principal, r.route) for r in ctl_trail} == {("svc-runner", "/cycles")}
    assert SERVICE_SCOPES["runner"] == (Scope.CONTROL, Scope.TRAIN)

