"""The residual oracle (issue 17 item 4) on the real C twin FMU, through the twin app.

* oracle calls between steps leave the simulation bit for bit as it was;
* with noise 0, ε(0|k) along a plan whose first move is applied equals the residual the
  controller records for step k (formed by ``Controller._residual_prev``) to 1e-9;
* a step that is not the current one: 409; bad shapes, bounds, NaN: 422; past the data set's
  end: 422;
* the endpoint is tagged twin-only in the OpenAPI schema.
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient

from services.controller.cycle import Controller
from services.twin.app import TWIN_ONLY_TAG, TwinPorts
from services.twin.app import create_app as create_twin
from services.twin.boundary import StoreBoundarySource
from services.twin.fake import fake_engine_factory
from services.twin.settings import TwinSettings
from shared.building import Building
from shared.clients.twin import TwinClient
from shared.errors import Conflict, InvalidInput
from shared.schemas.datastore import StepRecord
from shared.schemas.gateway import Inputs, SimulationCreate
from shared.schemas.twin import ResidualOracleRequest

START = datetime(2022, 12, 25, tzinfo=UTC)
HORIZON = 12


@pytest.fixture(scope="module")
def twin(tmp_path_factory: pytest.TempPathFactory, with_datasets) -> Iterator[TwinClient]:
    tmp = with_datasets(tmp_path_factory.mktemp("oracle"))
    with TestClient(create_twin(TwinSettings(data_dir=tmp, twin_engine="fmu"))) as tc:
        yield TwinClient(http=tc)


def _plan(building: Building, step: int, n: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """A plan that varies over the horizon and between steps: heating in the building zones,
    some cooling everywhere (within the zone limits)."""
    nb = len(building.building_idx)
    phase = np.arange(step, step + n)[:, None]
    q_heat_max = building.vector("q_heat_max_kw")[building.building_idx]
    q_cool_max = building.vector("q_cool_max_kw")
    qh = q_heat_max * (0.3 + 0.2 * np.sin(0.4 * phase + np.arange(nb)))
    qc = -q_cool_max * (0.1 + 0.05 * np.cos(0.3 * phase + np.arange(building.n_zones)))
    return qh, qc


def _request(step: int, qh: np.ndarray, qc: np.ndarray) -> ResidualOracleRequest:
    return ResidualOracleRequest(step=step, q_heat_kw=qh.tolist(), q_cool_kw=qc.tolist())


def _inputs(step: int, qh: np.ndarray, qc: np.ndarray) -> Inputs:
    return Inputs(step=step, q_heat_kw=qh.tolist(), q_cool_kw=qc.tolist(), p_bat_kw=5.0,
                  p_chp_kw=60.0)


def _drive(twin: TwinClient, building: Building, *, sigma: float, ask: bool,
           steps: int = 6) -> tuple[list, str]:
    sim = twin.create_simulation(SimulationCreate(dataset="synthetic-seed42", year=2023,
                                                  start_utc=START, seed=3,
                                                  sensor_noise_sigma_k=sigma))
    measured = []
    for k in range(steps):
        qh, qc = _plan(building, k)
        if ask:
            twin.residual_oracle(sim.id, _request(k, qh, qc))
            twin.residual_oracle(sim.id, _request(k, qh * 0.5, qc * 2.0))
        twin.put_inputs(sim.id, _inputs(k, qh[0], qc[0]))
        if ask:   # after the inputs are written, too
            twin.residual_oracle(sim.id, _request(k, qh[::-1].copy(), qc))
        twin.advance(sim.id, expected_step=k)
        measured.append(twin.measurements(sim.id).model_dump(mode="json"))
    state = twin.snapshot(sim.id).extra["state_sha256"]
    twin.delete_simulation(sim.id)
    return measured, str(state)


def test_oracle_calls_leave_the_simulation_bit_for_bit_as_it_was(twin, building) -> None:
    for sigma in (0.0, 0.05):   # the sensor-noise generator is part of the state, too
        plain, plain_state = _drive(twin, building, sigma=sigma, ask=False)
        asked, asked_state = _drive(twin, building, sigma=sigma, ask=True)
        assert asked == plain
        assert asked_state == plain_state


def test_eps0_equals_the_recorded_residual_when_the_first_move_is_applied(
        twin, building) -> None:
    sim = twin.create_simulation(SimulationCreate(dataset="synthetic-seed42", year=2023,
                                                  start_utc=START, sensor_noise_sigma_k=0.0))
    ctl = Controller(building, None, None, None, horizon_steps=HORIZON)
    worst = 0.0
    prev_meas = twin.measurements(sim.id)
    for k in range(5):
        qh, qc = _plan(building, k)
        oracle = twin.residual_oracle(sim.id, _request(k, qh, qc))
        eps = np.array(oracle.eps_k)
        assert eps.shape == (HORIZON, building.n_zones) and np.isfinite(eps).all()
        np.testing.assert_array_equal(oracle.theta_degc[0], prev_meas.theta_degc)
        twin.put_inputs(sim.id, _inputs(k, qh[0], qc[0]))
        twin.advance(sim.id, expected_step=k)
        meas = twin.measurements(sim.id)
        prev = StepRecord(
            step=k, time_utc=prev_meas.time_utc, warmup=True, theta_degc=prev_meas.theta_degc,
            e_bat_kwh=prev_meas.e_bat_kwh, theta_air_degc=prev_meas.theta_air_degc,
            p_dem_kw=prev_meas.p_dem_kw, p_server_kw=prev_meas.p_server_kw,
            p_pv_kw=prev_meas.p_pv_kw, tod_h=0.0, dow=0, q_heat_kw=qh[0].tolist(),
            q_cool_kw=qc[0].tolist(), p_bat_kw=5.0, p_chp_kw=60.0, p_grid_kw=0.0,
            x_hat_next_degc=prev_meas.theta_degc, eps_tilde_0=[0.0] * building.n_zones)
        degraded: list[str] = []
        recorded = ctl._residual_prev(prev, meas, degraded)
        assert degraded == [] and recorded is not None
        np.testing.assert_allclose(eps[0], recorded, rtol=0, atol=1e-9)
        # the oracle's later rows are real residuals too: not the first one repeated
        assert np.max(np.abs(eps[1:] - eps[0])) > 1e-6
        worst = max(worst, float(np.max(np.abs(eps[0] - recorded))))
        prev_meas = meas
    twin.delete_simulation(sim.id)
    assert worst < 1e-9


def test_bad_oracle_requests_are_refused_and_change_nothing(twin, building) -> None:
    sim = twin.create_simulation(SimulationCreate(dataset="synthetic-seed42", year=2023,
                                                  start_utc=START, sensor_noise_sigma_k=0.0))
    before = twin.snapshot(sim.id).extra["state_sha256"]
    qh, qc = _plan(building, 0)
    with pytest.raises(Conflict, match="step 0"):
        twin.residual_oracle(sim.id, _request(1, qh, qc))
    with pytest.raises(InvalidInput, match="q_heat_kw needs"):
        twin.residual_oracle(sim.id, _request(0, qh[:, :-1], qc))
    with pytest.raises(InvalidInput, match="outside its bounds"):
        twin.residual_oracle(sim.id, _request(0, -qh, qc))
    http = twin._http
    body = _request(0, qh, qc).model_dump()
    body["q_cool_kw"] = body["q_cool_kw"][:-1]
    r = http.post(f"/simulations/{sim.id}/residual-oracle", json=body)
    assert r.status_code == 422 and "same number of rows" in r.text
    r = http.post(f"/simulations/{sim.id}/residual-oracle",
                  content=_request(0, qh, qc).model_dump_json().replace("0.", "NaN", 1)
                  .encode(), headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert twin.snapshot(sim.id).extra["state_sha256"] == before
    assert twin.get_simulation(sim.id).step == 0
    twin.delete_simulation(sim.id)


class _EndingSource:
    """The shipped data set, ending ``END`` (a data set of real measurements ends somewhere)."""

    END = pd.Timestamp(START) + pd.Timedelta(days=2)

    def __init__(self, inner: StoreBoundarySource) -> None:
        self.inner = inner

    def load_span(self, dataset: str, start_utc: pd.Timestamp,
                  end_utc: pd.Timestamp) -> pd.DataFrame:
        if start_utc >= self.END:
            raise InvalidInput(f"data set {dataset!r} ends at {self.END}")
        return self.inner.load_span(dataset, start_utc, min(end_utc, self.END))


def test_a_plan_past_the_data_sets_end_is_refused(building, tmp_path) -> None:
    settings = TwinSettings(data_dir=tmp_path, twin_engine="fake")
    ports = TwinPorts.from_settings(settings, engine_factory=fake_engine_factory,
                                    engine_kind="fake", boundary_source=_EndingSource(
                                        StoreBoundarySource(tmp_path, building)))
    with TestClient(create_twin(settings, ports=ports)) as tc:
        twin = TwinClient(http=tc)
        sim = twin.create_simulation(SimulationCreate(dataset="synthetic-seed42", year=2023,
                                                      start_utc=START))
        qh, qc = _plan(building, 0, n=2 * 48 + 1)   # one step more than the data set has
        with pytest.raises(InvalidInput, match="data set ends before step 96"):
            twin.residual_oracle(sim.id, _request(0, qh, qc))
        ok = twin.residual_oracle(sim.id, _request(0, qh[:-1], qc[:-1]))
        assert len(ok.eps_k) == 2 * 48
        assert twin.measurements(sim.id).step == 0


def test_the_oracle_is_tagged_twin_only_in_the_openapi_schema(twin) -> None:
    schema = twin._http.get("/openapi.json").json()
    op = schema["paths"]["/simulations/{sim_id}/residual-oracle"]["post"]
    assert op["tags"] == [TWIN_ONLY_TAG] and op["x-twin-only"] is True
    assert "not part of the building gateway API" in op["description"]
    gateway_ops = [o for p in schema["paths"].values() for o in p.values()
                   if TWIN_ONLY_TAG in o.get("tags", [])]
    assert gateway_ops == [op]
