"""The control cycle against the real twin (fake engine) and datastore apps, through the
typed clients and the controller's adapters — the wiring the lifespan does with URLs."""

from __future__ import annotations

from datetime import UTC, datetime
from itertools import pairwise

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.controller.adapters import GatewayAdapter, RecorderAdapter
from services.controller.app import ControllerPorts, create_app
from services.controller.settings import ControllerSettings
from services.datastore.app import create_app as create_datastore
from services.datastore.settings import DatastoreSettings
from services.twin.app import create_app as create_twin
from services.twin.settings import TwinSettings
from shared.building import load_building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.twin import TwinClient
from shared.model import discrete_model, q_other_kw
from shared.schemas.controller import CycleRequest
from shared.schemas.datastore import RunCreate
from shared.schemas.gateway import SimulationCreate


@pytest.fixture(scope="module")
def stack(tmp_path_factory, with_datasets):
    tmp = with_datasets(tmp_path_factory.mktemp("ctl"))
    with TestClient(create_twin(TwinSettings(data_dir=tmp, twin_engine="fake"))) as twin_tc, \
            TestClient(create_datastore(DatastoreSettings(data_dir=tmp, database_url=None,
                                                          db_schema=None))) as ds_tc:
        twin, ds = TwinClient(http=twin_tc), DatastoreClient(http=ds_tc)
        sim = twin.create_simulation(SimulationCreate(
            dataset="synthetic-seed42", year=2023, start_utc=datetime(2022, 12, 25, tzinfo=UTC)))
        run = ds.create_run(RunCreate(run_id="ctl-it", scenario="S0", year=2023,
                                      dataset="synthetic-seed42", building_fingerprint="x",
                                      code_version="test"))
        ports = ControllerPorts(building=load_building(), gateway=GatewayAdapter(twin),
                                estimator=None, recorder=RecorderAdapter(ds))
        with TestClient(create_app(ControllerSettings(horizon_steps=12), ports=ports)) as tc:
            yield twin, ds, ControllerClient(http=tc), sim.id, run.run_id


def test_cycles_drive_the_twin_and_record_in_the_datastore(stack) -> None:
    twin, ds, ctl, sim_id, run_id = stack
    b = load_building()
    for k in range(5):
        out = ctl.cycle(CycleRequest(run_id=run_id, simulation_id=sim_id, step=k, warmup=True))
        assert out.degraded == [] and out.record.solver_status == "optimal"
        twin.advance(sim_id, expected_step=k)
    records = ds.read_steps(run_id)
    assert [r.step for r in records] == list(range(5))
    # ε(k−1) from the stored x(k−1), x(k), delivered u(k−1) and θ_air(k−1), by hand
    model = discrete_model(b)
    q_other = q_other_kw(b, b.ocp.theta_ground_mean_degc)
    for prev, cur in pairwise(records):
        u = np.concatenate([cur.delivered["q_heat_kw"], cur.delivered["q_cool_kw"]])
        d = np.concatenate([[prev.theta_air_degc], q_other])
        hand = np.array(cur.theta_degc) - (model.A @ np.array(prev.theta_degc) + model.B @ u
                                           + model.S @ d)
        np.testing.assert_allclose(cur.residual_prev, hand, atol=1e-9)
    # a retried cycle is answered from the datastore, the twin is not touched
    again = ctl.cycle(CycleRequest(run_id=run_id, simulation_id=sim_id, step=4, warmup=True))
    assert again.replayed and again.record == records[4]
    assert twin.measurements(sim_id).step == 5


def test_cycle_for_an_unknown_run_or_simulation_is_404_and_changes_nothing(stack) -> None:
    """Issue #11: these were a 500 (KeyError relaying the datastore's or twin's 404)."""
    twin, ds, ctl, sim_id, run_id = stack
    step = twin.measurements(sim_id).step
    n_before = ds.run_status(run_id).n_steps
    for body in ({"run_id": "no-such-run", "simulation_id": sim_id, "step": step},
                 {"run_id": run_id, "simulation_id": "no-such-sim", "step": step}):
        r = ctl._http.post("/cycles", json=body)
        assert r.status_code == 404, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        problem = r.json()
        assert problem["code"] == "not_found" and problem["instance"] == "/cycles"
        assert "no-such" in problem["detail"]
    assert ds.run_status(run_id).n_steps == n_before
    assert twin.measurements(sim_id).step == step
