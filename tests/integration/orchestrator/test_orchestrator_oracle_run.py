"""A short SO run (issue 17 item 4) driven in-process by the orchestrator's RunDriver against
the real twin FMU, controller and datastore apps: its ε̃ came from the twin's residual oracle,
and with sensor noise 0 its one-step prediction error is far below S0's over the same days."""

from __future__ import annotations

from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.controller.adapters import GatewayAdapter, OracleAdapter, RecorderAdapter
from services.controller.app import ControllerPorts
from services.controller.app import create_app as create_controller
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as create_datastore
from services.datastore.settings import DatastoreSettings
from services.orchestrator import metrics
from services.orchestrator.datastore_io import read_run_frame
from services.orchestrator.frames import used_model_versions
from services.orchestrator.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.scenarios import Period, RunSpec
from services.twin.app import create_app as create_twin
from services.twin.settings import TwinSettings
from shared.building import Building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.schemas.controller import ORACLE_MODEL_NAME

DATASET = "synthetic-seed42"
NOWHERE = "http://127.0.0.1:9"   # S0 and SO never train: the estimator is never asked


@pytest.fixture(scope="module")
def runs(building: Building, tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("oracle-run")
    tz = ZoneInfo(building.site.timezone)
    # 6 h of warm-up, then one winter day (local)
    period = Period(datetime(2023, 1, 17, tzinfo=tz), datetime(2023, 1, 18, tzinfo=tz), 0.25,
                    building.ocp.ts_s)
    with TestClient(create_twin(TwinSettings(data_dir=tmp, twin_engine="fmu"))) as twin_tc, \
            TestClient(create_datastore(DatastoreSettings(data_dir=tmp, database_url=None,
                                                          db_schema=None))) as ds_tc:
        twin, ds = TwinClient(http=twin_tc), DatastoreClient(http=ds_tc)
        ports = ControllerPorts(building=building, gateway=GatewayAdapter(twin), estimator=None,
                                recorder=RecorderAdapter(ds), oracle=OracleAdapter(twin))
        with TestClient(create_controller(ControllerSettings(), ports=ports)) as ctl_tc:
            clients = StackClients(twin=twin, controller=ControllerClient(http=ctl_tc),
                                   estimator=EstimatorClient(NOWHERE), datastore=ds)
            driver = RunDriver(clients, building, tmp,
                               options=RunOptions(seed=42, sensor_noise_sigma_k=0.0,
                                                  tag="oracle-it"))
            out = {}
            for name in ("S0", "SO"):
                run = driver.run(RunSpec(name, 2023, period, DATASET))
                assert run.status.value == "finished"
                out[name] = (run, read_run_frame(ds, run.run_id, building))
            yield out


def test_the_so_run_took_its_eps_tilde_from_the_oracle(runs) -> None:
    run, frame = runs["SO"]
    assert run.config["eps_source"] == "oracle" and "weight_monetary" not in run.config
    assert set(frame["model_name"]) == {ORACLE_MODEL_NAME}
    assert used_model_versions(frame) == [ORACLE_MODEL_NAME]
    assert all(not d for d in frame["degraded"])
    eps_cols = [c for c in frame.columns if c.startswith("eps_tilde_0_")]
    assert np.abs(frame[eps_cols].to_numpy()).max() > 1e-3   # a real, non-zero ε̃
    s0_run, s0_frame = runs["S0"]
    assert "eps_source" not in s0_run.config and s0_frame["model_name"].isna().all()


def test_the_so_runs_one_step_error_is_near_zero_and_far_below_s0s(runs, building) -> None:
    so = metrics.run_metrics(runs["SO"][1], building)
    s0 = metrics.run_metrics(runs["S0"][1], building)
    assert so["n_error_steps"] == s0["n_error_steps"] > 40
    # the oracle's ε̃(0|k) was formed along a plan whose first move differs from the one the
    # last re-solve applied only by what the last pass changed: a residual of that, no more
    assert so["wmare_k"] < 1e-4 < 1e-2 < s0["wmare_k"]
    assert so["wmare_k"] < 0.05 * s0["wmare_k"]
    print(f"WMARE S0 {s0['wmare_k'] * 1e3:.3f} mK, SO {so['wmare_k'] * 1e3:.5f} mK; "
          f"RMSE S0 {s0['rmse_k'] * 1e3:.1f} mK, SO {so['rmse_k'] * 1e3:.1f} mK")
