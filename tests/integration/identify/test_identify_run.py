"""`ems identify --run`'s reader against the real datastore app (in-process, SQLite).

Records are written as the controller writes them — step k's record holds what the plant
delivered over k−1 → k and the plan of step k — from data of the independent gray-box
reference (``tests/unit/identify/identify_synthetic.py``); read back, they must give exactly the
data they were made from, and the fit recovers the parameters behind them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from services.orchestrator.cli.identify_cli import read_run_frame
from services.orchestrator.run.identify import (
    Period,
    identify,
    parameters_of,
    read_csv,
    series_from_frame,
    with_parameters,
    write_csv,
    zone_columns,
)
from shared.building import Building
from shared.errors import InvalidInput
from shared.schemas.datastore import RunCreate, StepRecord

sys.path.insert(0, str(Path(__file__).parents[2] / "unit" / "identify"))
from identify_synthetic import START_UTC, make_frame

N_STEPS = 12 * 48
WARMUP_STEPS = 48
PLAN_OFFSET_KW = 3.0
"""The plan differs from what was delivered by this much, so the reader's choice shows."""


def _truth(building: Building) -> tuple[Building, np.ndarray]:
    params = parameters_of(building)
    values = np.array([p.nominal for p in params]) * np.random.default_rng(8).uniform(
        0.75, 1.3, len(params))
    return with_parameters(building, params, values), values


def _records(building: Building, frame: pd.DataFrame) -> list[StepRecord]:
    n, n_b = building.n_zones, len(building.building_idx)
    theta = frame[zone_columns("theta_degc", n)].to_numpy()
    q_heat = frame[zone_columns("q_heat_kw", n_b)].to_numpy()
    q_cool = frame[zone_columns("q_cool_kw", n)].to_numpy()
    recs = []
    for k in range(len(frame)):
        t = frame["time_utc"].iloc[k]
        delivered = None if k == 0 else {
            "q_heat_kw": q_heat[k - 1].tolist(), "q_cool_kw": q_cool[k - 1].tolist(),
            "p_bat_kw": 0.0, "p_chp_kw": 0.0, "q_rad_kw": float(q_heat[k - 1].sum()),
            "p_grid_kw": 300.0}
        recs.append(StepRecord(
            step=k, time_utc=t.to_pydatetime(), warmup=k < WARMUP_STEPS,
            theta_degc=theta[k].tolist(), e_bat_kwh=50.0,
            theta_air_degc=float(frame["theta_air_degc"].iloc[k]), p_dem_kw=-250.0,
            p_server_kw=[-30.0, -22.0], p_pv_kw=0.0, tod_h=(t.hour + t.minute / 60) % 24,
            dow=t.weekday(), q_heat_kw=(q_heat[k] + PLAN_OFFSET_KW).tolist(),
            q_cool_kw=np.minimum(q_cool[k] + PLAN_OFFSET_KW, 0.0).tolist(), p_bat_kw=0.0,
            p_chp_kw=0.0, p_grid_kw=300.0, delivered=delivered,
            x_hat_next_degc=theta[k].tolist(), eps_tilde_0=[0.0] * n,
        ))
    return recs


def test_a_run_reads_back_as_its_data_and_identifies(datastore, building: Building,
                                                     tmp_path: Path) -> None:
    truth, true_values = _truth(building)
    frame = make_frame(truth, N_STEPS, seed=21)
    datastore.create_run(RunCreate(run_id="S0-2023-id", scenario="S0", year=2023,
                                dataset="synthetic", building_fingerprint=building.fingerprint(),
                                code_version="test"))
    datastore.write_steps("S0-2023-id", _records(building, frame))
    read, source = read_run_frame(datastore, "S0-2023-id", building)
    assert source["run_id"] == "S0-2023-id" and source["steps"] == N_STEPS
    expected = series_from_frame(frame.assign(warmup=np.arange(N_STEPS) < WARMUP_STEPS),
                                 building)
    got = series_from_frame(read, building)
    # every input but the last row's (no record after it: the plan) is the delivered one
    np.testing.assert_array_equal(got.u_kw[:-1], expected.u_kw[:-1])
    np.testing.assert_array_equal(got.theta_degc, expected.theta_degc)
    np.testing.assert_array_equal(got.warmup, expected.warmup)
    # the CSV export reads back to the same numbers
    write_csv(read, tmp_path / "run.csv")
    assert read_csv(tmp_path / "run.csv", building).fingerprint() == got.fingerprint()
    day = pd.Timedelta(days=1)
    result = identify(got, building, Period(START_UTC, START_UTC + 9 * day),
                      Period(START_UTC + 9 * day, START_UTC + 12 * day), multi_step=False)
    assert result.train_transitions == 8 * 48      # the warm-up day starts none
    is_c = np.array([p.field == "c_th_kwh_per_k" for p in result.params])
    np.testing.assert_allclose(result.values[is_c], true_values[is_c], rtol=0.03)


def test_a_run_made_with_another_description_is_refused(datastore, building: Building) -> None:
    datastore.create_run(RunCreate(run_id="S0-2022-x", scenario="S0", year=2022,
                                dataset="synthetic", building_fingerprint="0123456789abcdef",
                                code_version="test"))
    with pytest.raises(InvalidInput, match="--building"):
        read_run_frame(datastore, "S0-2022-x", building)
