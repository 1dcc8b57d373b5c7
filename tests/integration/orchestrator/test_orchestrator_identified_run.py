"""The study with an identified model (issue 17 item 3), driven in-process by the
orchestrator's RunDriver against the real twin FMU, controller and datastore apps: a short S0
run of 2022, the model identified from it, and S0i of 2023 over a day, whose run record names
the identified model and whose recorded residuals and predictions are formed with it."""

from __future__ import annotations

from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from inprocess_stack import DATASET, in_process_driver

from services.orchestrator.run.identified import identified_model, identified_path
from services.orchestrator.run.identify import RUN_FIELDS, frame_from_run_columns, series_from_frame
from services.orchestrator.run.runner import MODEL_SOURCE_KEY
from services.orchestrator.run.scenarios import Period, RunSpec
from shared.building import Building, load_building
from shared.errors import InvalidInput
from shared.model import discrete_model, q_other_kw, residual, stack_disturbances
from shared.schemas.controller import MODEL_BUILDING_KEY

pytestmark = pytest.mark.slow



@pytest.fixture(scope="module")
def study(building: Building, tmp_path_factory: pytest.TempPathFactory, with_datasets):
    tmp = with_datasets(tmp_path_factory.mktemp("identified-run"))
    tz = ZoneInfo(building.site.timezone)
    s0 = Period(datetime(2022, 1, 17, tzinfo=tz), datetime(2022, 1, 20, tzinfo=tz), 0.25,
                building.ocp.ts_s)   # 6 h warm-up, 3 days: trained on 2.25, validated on 0.75
    s0i = Period(datetime(2023, 1, 17, tzinfo=tz), datetime(2023, 1, 18, tzinfo=tz), 0.25,
                 building.ocp.ts_s)
    with in_process_driver(building, tmp, "ident-it") as (driver, ds):
        with pytest.raises(InvalidInput, match=r"S0-2022-ident-it.*does not exist"):
            driver.run(RunSpec("S0i", 2023, s0i, DATASET))
        s0_run = driver.run(RunSpec("S0", 2022, s0, DATASET))
        s0i_run = driver.run(RunSpec("S0i", 2023, s0i, DATASET))
        assert s0_run.status.value == s0i_run.status.value == "finished"
        columns = ds.read_columns_frame(s0i_run.run_id, fields=[
            *RUN_FIELDS, "x_hat_next_degc", "residual_prev"])
        again = identified_model(ds, s0_run.run_id, building, tmp)
        yield {"tmp": tmp, "s0": s0_run, "s0i": s0i_run, "columns": columns,
               "again": again, "ds": ds}


def test_the_run_record_names_the_identified_model(study, building) -> None:
    run, s0 = study["s0i"], study["s0"]
    model = Building.model_validate(run.config[MODEL_BUILDING_KEY])
    assert run.config[MODEL_SOURCE_KEY] == s0.run_id
    assert run.building_fingerprint == building.fingerprint() != model.fingerprint()
    prov = model.provenance
    assert prov is not None
    assert prov["source"]["run_id"] == s0.run_id and prov["horizon_steps"] == 18
    assert prov["base_building"]["fingerprint"] == building.fingerprint()
    # the file it came from, and the same data give the same description again
    path = identified_path(study["tmp"], s0.run_id)
    assert load_building(path).fingerprint() == model.fingerprint()
    assert study["again"].fingerprint() == model.fingerprint()
    text = path.read_text()
    path.unlink()
    identified_model(study["ds"], s0.run_id, building, study["tmp"])
    assert path.read_text() == text
    assert "model_building" not in s0.config


def test_its_residuals_and_predictions_are_formed_with_the_identified_model(
        study, building) -> None:
    model_b = Building.model_validate(study["s0i"].config[MODEL_BUILDING_KEY])
    cols = study["columns"].sort_values("step").reset_index(drop=True)
    series = series_from_frame(frame_from_run_columns(cols, building), building)
    n, ks = building.n_zones, np.arange(len(cols) - 1)
    recorded = cols[[f"residual_prev_{i}" for i in range(1, n + 1)]].to_numpy(float)[1:]

    def eps(b: Building) -> np.ndarray:
        d = stack_disturbances(series.theta_air_degc[ks], q_other_kw(
            b, b.ocp.theta_ground_mean_degc))
        return residual(discrete_model(b), series.theta_degc[ks], series.theta_degc[ks + 1],
                        series.u_kw[ks], d)

    np.testing.assert_allclose(recorded, eps(model_b), atol=1e-9)
    assert np.abs(recorded - eps(building)).max() > 1e-3   # not the nominal model's
    # x̂(1|k) = A x + B u + S d of the identified model with the planned move (ε̃ = 0)
    m = discrete_model(model_b)
    q = q_other_kw(model_b, model_b.ocp.theta_ground_mean_degc)
    theta = cols[[f"theta_degc_{i}" for i in range(1, n + 1)]].to_numpy(float)
    u = np.hstack([cols[[f"q_heat_kw_{i}" for i in range(1, len(building.building_idx) + 1)]],
                   cols[[f"q_cool_kw_{i}" for i in range(1, n + 1)]]]).astype(float)
    d = stack_disturbances(cols["theta_air_degc"].to_numpy(float), q)
    x_hat = cols[[f"x_hat_next_degc_{i}" for i in range(1, n + 1)]].to_numpy(float)
    np.testing.assert_allclose(x_hat, theta @ m.A.T + u @ m.B.T + d @ m.S.T, atol=1e-6)
