"""`ems report`'s reader against the real datastore app (in-process, SQLite): same numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from services.orchestrator.study import metrics
from services.orchestrator.study.datastore_io import read_run_frame, read_study_inputs
from services.orchestrator.study.report import write_study_report
from shared.building import Building
from shared.schemas.datastore import RunCreate, StepRecord
from shared.step_frame import zone_columns

N_STEPS = 420
WARMUP = 336


def _records(building: Building, seed: int) -> tuple[list[StepRecord], pd.DataFrame]:
    """Records with a known remaining error, and the flat frame they should read back as."""
    rng = np.random.default_rng(seed)
    n, n_b = building.n_zones, len(building.building_idx)
    start = pd.Timestamp("2023-01-31 12:00", tz="UTC") - pd.Timedelta(minutes=30 * WARMUP)
    theta = 22 + rng.normal(0, 0.3, (N_STEPS, n))
    r = rng.normal(0, 0.04, (N_STEPS, n))
    x_hat = np.vstack([theta[1:], theta[-1:]]) - r
    p_grid = rng.uniform(-100, 500, N_STEPS)
    p_chp = rng.uniform(0, 199, N_STEPS)
    # within each zone's heating capacity: the datastore refuses more (building.yaml)
    q_heat = rng.uniform(0, 1, (N_STEPS, n_b)) * building.vector("q_heat_max_kw")[
        building.building_idx]
    recs = []
    for k in range(N_STEPS):
        t = start + pd.Timedelta(minutes=30 * k)
        delivered = None if k == 0 else {
            "q_heat_kw": q_heat[k - 1].tolist(), "q_cool_kw": [0.0] * n, "p_bat_kw": 0.0,
            "p_chp_kw": float(p_chp[k - 1]), "q_rad_kw": 10.0, "p_grid_kw": float(p_grid[k - 1]) + 5.0,
        }
        recs.append(StepRecord(
            step=k, time_utc=t.to_pydatetime(), warmup=k < WARMUP, theta_degc=theta[k].tolist(),
            e_bat_kwh=50.0, theta_air_degc=3.0, p_dem_kw=-250.0, p_server_kw=[-30.0, -22.0],
            p_pv_kw=0.0, tod_h=(t.hour + t.minute / 60 + 1) % 24, dow=t.weekday(),
            q_heat_kw=q_heat[k].tolist(), q_cool_kw=[0.0] * n, p_bat_kw=0.0,
            p_chp_kw=float(p_chp[k]), p_grid_kw=float(p_grid[k]), delivered=delivered,
            x_hat_next_degc=x_hat[k].tolist(), eps_tilde_0=[0.0] * n,
            model_name=None if k < 380 else "run-S1", model_version=None if k < 380 else 3,
            degraded=["estimator_unavailable: down"] if k == 400 else [],
        ))
    flat = pd.DataFrame({"step": range(N_STEPS), "time_utc": start + pd.to_timedelta(
        np.arange(N_STEPS) * 30, unit="min"), "warmup": np.arange(N_STEPS) < WARMUP,
        "p_grid_kw": p_grid, "p_chp_kw": p_chp})
    flat[zone_columns("theta_degc", n)] = theta
    flat[zone_columns("x_hat_next_degc", n)] = x_hat
    flat[zone_columns("q_heat_kw", n_b)] = q_heat
    return recs, flat


def test_read_back_gives_the_same_numbers(datastore, building, tmp_path: Path) -> None:
    recs, flat = _records(building, seed=5)
    run = datastore.create_run(RunCreate(run_id="S1-2023", scenario="S1", year=2023,
                                      dataset="synthetic-seed42",
                                      building_fingerprint=building.fingerprint(),
                                      code_version="0.1.0"))
    datastore.write_steps(run.run_id, recs)

    frame = read_run_frame(datastore, run.run_id, building, delivered=False)
    assert metrics.run_metrics(frame, building) == pytest.approx(
        metrics.run_metrics(flat, building), rel=1e-12)
    assert metrics.energy_kpis(frame, building) == pytest.approx(
        metrics.energy_kpis(flat, building), rel=1e-12)

    with_delivered = read_run_frame(datastore, run.run_id, building, delivered=True)
    kpis = metrics.energy_kpis(with_delivered, building)
    evaluated = flat["warmup"].to_numpy() == 0
    # delivered grid power is 5 kW above the plan for every step but the last (no delivery)
    p_used = flat["p_grid_kw"].to_numpy() + np.r_[np.full(N_STEPS - 1, 5.0), 0.0]
    assert kpis["grid_import_kwh"] == pytest.approx(
        (np.maximum(p_used, 0) * 0.5)[evaluated].sum(), rel=1e-12)
    assert kpis["gas_boiler_kwh"] == pytest.approx(
        10.0 / 0.92 * 0.5 * (evaluated.sum() - 1)
        + metrics.step_powers(flat, building)["q_rad_kw"].iloc[-1] / 0.92 * 0.5, rel=1e-12)
    assert kpis["n_planned_fallback"] == 1

    runs, frames = read_study_inputs(datastore, [run.run_id], building, delivered=True)
    result = write_study_report(runs, frames, tmp_path / "report", building)
    versions = pd.read_csv(result.files["versions.csv"]).iloc[0]
    assert versions["models"] == "run-S1:3"
    assert versions["degraded"] == "estimator_unavailable: 1"
    assert versions["dataset"] == "synthetic-seed42"
    assert versions["building_fingerprint"] == building.fingerprint()
