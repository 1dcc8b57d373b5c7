"""Metrics and KPIs against hand calculations (DESIGN §6, §2.3) and their invariants."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.testing import assert_allclose
from orchestrator_synthetic import make_run_frame

from services.orchestrator.study import metrics
from shared.building import Building
from shared.errors import InvalidInput
from shared.step_frame import normalize_step_frame, zone_columns

C_TH = np.array([30, 30, 120, 100, 40, 25, 20, 4, 3], float)  # DESIGN §2.1, kWh/K
C_ALL = C_TH.sum()  # 372
C_BUILDING = C_TH[:7].sum()  # 365


def test_weights_are_the_capacity_shares(building: Building) -> None:
    assert_allclose(building.metric_weights, C_TH / 372.0, rtol=0, atol=1e-15)
    assert_allclose(building.comfort_weights, C_TH[:7] / 365.0, rtol=0, atol=1e-15)


def test_array_metrics_by_hand() -> None:
    w = np.array([0.25, 0.75])
    r = np.array([[1.0, -2.0], [-1.0, 0.0]])
    # WARE = [0.25·1 + 0.75·2, 0.25·1] = [1.75, 0.25]
    assert_allclose(metrics.ware(r, w), [1.75, 0.25], atol=1e-15)
    assert metrics.wmare(r, w) == pytest.approx(1.0, abs=1e-15)
    # signed: [0.25 − 1.5, −0.25] → mean −0.75
    assert metrics.wmre(r, w) == pytest.approx(-0.75, abs=1e-15)
    theta = np.array([[22.0, 20.0], [24.0, 22.0]])
    # each zone sqrt((0 + 4) / 2) = √2 → weighted √2
    assert metrics.tracking_rmse(theta, w, 22.0) == pytest.approx(math.sqrt(2), abs=1e-15)
    assert math.isnan(metrics.wmare(np.empty((0, 2)), w))


def _hand_frame(building: Building, times: pd.DatetimeIndex) -> pd.DataFrame:
    """Five steps, step 0 warm-up, with r(1..3) set by hand and θ_1 off its set point."""
    n = building.n_zones
    theta = np.full((5, n), 22.0)
    theta[0, :] = 30.0  # warm-up: must not count
    theta[1:, 0] = [22.0, 23.0, 21.0, 22.0]
    r = np.zeros((5, n))
    r[0, 2] = 5.0  # warm-up step's error: must not count
    r[1, 2] = 0.6  # hall_a
    r[2, 7] = -1.0  # server_1
    r[3, 0], r[3, 8] = 0.3, -0.3  # office_north, server_2
    x_hat = np.vstack([theta[1:], theta[-1:]]) - r
    frame = pd.DataFrame({"step": range(5), "time_utc": times, "warmup": [True] + [False] * 4})
    frame[zone_columns("theta_degc", n)] = theta
    frame[zone_columns("x_hat_next_degc", n)] = x_hat
    return frame


def test_run_metrics_by_hand(building: Building) -> None:
    times = pd.date_range("2023-03-01T00:00Z", periods=5, freq="30min")
    frame = _hand_frame(building, times)
    got = metrics.run_metrics(frame, building)
    # r(4) has no successor; r(0) is warm-up → three error steps
    assert got["n_error_steps"] == 3 and got["n_steps"] == 4
    wmare = (0.6 * 120 + 1.0 * 4 + 0.3 * 30 + 0.3 * 3) / C_ALL / 3
    wmre = (0.6 * 120 - 1.0 * 4 + 0.3 * 30 - 0.3 * 3) / C_ALL / 3
    rmse = 30 / C_BUILDING * math.sqrt((0 + 1 + 1 + 0) / 4)
    assert got["wmare_k"] == pytest.approx(wmare, rel=1e-12)
    assert got["wmre_k"] == pytest.approx(wmre, rel=1e-12)
    assert got["rmse_k"] == pytest.approx(rmse, rel=1e-12)


def test_months_are_local_calendar_months(building: Building) -> None:
    # 22:00Z on 31 Jan is 23:00 in Berlin; from 23:00Z it is 1 February locally.
    times = pd.date_range("2023-01-31T22:00Z", periods=5, freq="30min")
    frame = _hand_frame(building, times)
    monthly = metrics.monthly_metrics(frame, building)
    assert list(monthly.index) == ["2023-01", "2023-02"]
    jan, feb = monthly.loc["2023-01"], monthly.loc["2023-02"]
    # January: step 1 (22:30Z) only; February: steps 2, 3 (errors) and 2..4 (tracking)
    assert jan["n_error_steps"] == 1 and jan["n_steps"] == 1
    assert feb["n_error_steps"] == 2 and feb["n_steps"] == 3
    assert jan["wmare_k"] == pytest.approx(0.6 * 120 / C_ALL, rel=1e-12)
    assert feb["wmre_k"] == pytest.approx((-4 + 9 - 0.9) / C_ALL / 2, rel=1e-12)
    assert jan["rmse_k"] == pytest.approx(0.0, abs=1e-15)
    assert feb["rmse_k"] == pytest.approx(30 / C_BUILDING * math.sqrt(2 / 3), rel=1e-12)


def test_residual_source_matches_prediction_when_consistent(building, run_frame) -> None:
    frame = run_frame(n_steps=400, warmup_steps=20, seed=3)
    a = metrics.remaining_error(frame, building, source="prediction")
    b = metrics.remaining_error(frame, building, source="residual")
    assert_allclose(a.to_numpy(dtype=float), b.to_numpy(dtype=float), atol=1e-12)


def test_gap_drops_only_the_step_before_it(building, run_frame) -> None:
    frame = run_frame(n_steps=50, warmup_steps=0)
    r_full = metrics.remaining_error(frame, building)
    r_gap = metrics.remaining_error(frame.drop(index=20), building)
    assert set(r_full["step"]) - set(r_gap["step"]) == {19, 20}


def test_a_run_with_only_warmup_has_no_numbers(building, run_frame) -> None:
    frame = run_frame(n_steps=10, warmup_steps=10)
    got = metrics.run_metrics(frame, building)
    assert got["n_steps"] == 0 and math.isnan(got["wmare_k"]) and math.isnan(got["rmse_k"])
    assert metrics.monthly_metrics(frame, building).empty
    assert metrics.energy_kpis(frame, building)["grid_import_kwh"] == 0.0


def test_energy_kpis_by_hand(building: Building) -> None:
    n_b = len(building.building_idx)
    frame = pd.DataFrame(
        {"step": range(4), "time_utc": pd.date_range("2023-05-10T08:00Z", periods=4, freq="30min"),
         "warmup": [True, False, False, False],
         "p_grid_kw": [900.0, 200.0, -100.0, 50.0], "p_chp_kw": [199.0, 66.0, 0.0, 33.0]}
    )
    q_heat = np.zeros((4, n_b))
    q_heat[:, 0] = [500.0, 200.0, 0.0, 10.0]
    frame[zone_columns("q_heat_kw", n_b)] = q_heat
    got = metrics.energy_kpis(frame, building)
    gas_chp = (66 + 33) / 0.33 * 0.5
    q_rad = 200 - 66 / 0.677  # step 3: 10 kW is below the CHP heat → no boiler
    gas_boiler = q_rad / 0.92 * 0.5
    assert got["grid_import_kwh"] == pytest.approx((200 + 50) * 0.5, rel=1e-12)
    assert got["grid_export_kwh"] == pytest.approx(100 * 0.5, rel=1e-12)
    assert got["gas_chp_kwh"] == pytest.approx(gas_chp, rel=1e-12)
    assert got["gas_boiler_kwh"] == pytest.approx(gas_boiler, rel=1e-12)
    assert got["peak_import_kw"] == pytest.approx(200.0)
    energy = 0.25 * 125 - 0.07 * 50 + 0.08 * (gas_chp + gas_boiler)
    assert got["energy_cost_eur"] == pytest.approx(energy, rel=1e-12)
    assert got["peak_cost_eur"] == pytest.approx(15 * 200, rel=1e-12)
    assert got["total_cost_eur"] == pytest.approx(energy + 3000, rel=1e-12)
    assert got["n_planned_fallback"] == 3
    # step 3: 33 kW_el make 33/0.677 = 48.7 kW of heat, the zones take 10 kW, the rest is rejected
    assert got["chp_heat_dumped_kwh"] == pytest.approx((33 / 0.677 - 10) * 0.5, rel=1e-12)


def test_delivered_values_replace_the_plan(building: Building) -> None:
    n_b = len(building.building_idx)
    frame = pd.DataFrame(
        {"step": range(3), "time_utc": pd.date_range("2023-05-10T08:00Z", periods=3, freq="30min"),
         "warmup": False, "p_grid_kw": [100.0, 100.0, 100.0], "p_chp_kw": 0.0,
         # reported at k: what was delivered over k−1 → k
         "delivered_p_grid_kw": [np.nan, 300.0, 40.0], "delivered_p_chp_kw": [np.nan, 0.0, 0.0],
         "delivered_q_rad_kw": [np.nan, 92.0, 0.0]}
    )
    frame[zone_columns("q_heat_kw", n_b)] = 0.0
    powers = metrics.step_powers(frame, building)
    assert_allclose(powers["p_grid_kw"], [300.0, 40.0, 100.0])
    assert list(powers["delivered"]) == [True, True, False]
    got = metrics.energy_kpis(frame, building)
    assert got["grid_import_kwh"] == pytest.approx((300 + 40 + 100) * 0.5)
    assert got["gas_boiler_kwh"] == pytest.approx(92 / 0.92 * 0.5)
    assert got["peak_import_kw"] == pytest.approx(300.0)


def test_peak_cost_counts_each_local_month(building: Building) -> None:
    n_b = len(building.building_idx)
    # 22:30Z and 23:00Z on 30 April: 00:30 / 01:00 on 1 May locally (CEST) — both May
    times = pd.to_datetime(["2023-04-30T21:00Z", "2023-04-30T21:30Z", "2023-04-30T22:00Z"])
    frame = pd.DataFrame({"step": [0, 1, 2], "time_utc": times, "warmup": False,
                          "p_grid_kw": [100.0, 50.0, 80.0], "p_chp_kw": 0.0})
    frame[zone_columns("q_heat_kw", n_b)] = 0.0
    monthly = metrics.monthly_energy(frame, building)
    assert list(monthly.index) == ["2023-04", "2023-05"]
    assert_allclose(monthly["peak_import_kw"], [100.0, 80.0])
    assert metrics.energy_kpis(frame, building)["peak_cost_eur"] == pytest.approx(15 * 180)


def test_missing_columns_are_invalid_input(building: Building) -> None:
    frame = pd.DataFrame({"step": [0], "time_utc": ["2023-01-01T00:00Z"], "warmup": [False]})
    with pytest.raises(InvalidInput, match="theta_degc_1"):
        normalize_step_frame(frame, building)


def test_normalize_spreads_record_lists(building: Building, run_frame) -> None:
    flat = run_frame(n_steps=30, warmup_steps=5)
    n, n_b = building.n_zones, len(building.building_idx)
    records = flat[["step", "time_utc", "warmup", "p_grid_kw", "p_chp_kw"]].copy()
    for prefix, width in (("theta_degc", n), ("x_hat_next_degc", n), ("q_heat_kw", n_b)):
        records[prefix] = flat[zone_columns(prefix, width)].to_numpy().tolist()
    records["delivered"] = [None] + [
        {"p_grid_kw": 1.0, "p_chp_kw": 2.0, "q_rad_kw": 3.0, "p_bat_kw": 0.0,
         "q_heat_kw": [0.0] * n_b, "q_cool_kw": [0.0] * n}
    ] * 29
    got = normalize_step_frame(records.sample(frac=1.0, random_state=1), building)
    assert list(got["step"]) == list(range(30))
    assert_allclose(got[zone_columns("theta_degc", n)], flat[zone_columns("theta_degc", n)])
    assert got["delivered_p_grid_kw"].isna().sum() == 1
    assert metrics.run_metrics(got, building) == metrics.run_metrics(flat, building)


# --- properties ----------------------------------------------------------------------

finite = st.floats(-5, 5, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(r=arrays(float, st.tuples(st.integers(1, 30), st.just(4)), elements=finite),
       raw_w=arrays(float, 4, elements=st.floats(0.01, 10)), scale=finite)
def test_ware_bounds_and_homogeneity(r: np.ndarray, raw_w: np.ndarray, scale: float) -> None:
    w = raw_w / raw_w.sum()
    assert (metrics.ware(r, w) >= 0).all()
    assert metrics.wmare(r, w) >= abs(metrics.wmre(r, w)) - 1e-12
    assert metrics.wmare(scale * r, w) == pytest.approx(abs(scale) * metrics.wmare(r, w),
                                                        rel=1e-9, abs=1e-12)
    # WARE never exceeds the largest absolute error of its row (weights sum to 1)
    assert (metrics.ware(r, w) <= np.abs(r).max(axis=1) + 1e-12).all()


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), perm_seed=st.integers(0, 2**31 - 1),
       n_steps=st.integers(5, 200), bias=st.floats(-0.2, 0.2))
def test_metrics_invariant_to_row_order(building, seed, perm_seed, n_steps, bias) -> None:
    frame = make_run_frame(building, start_local="2023-01-31 20:00", n_steps=n_steps,
                           warmup_steps=min(3, n_steps - 1), seed=seed, bias_k=bias)
    shuffled = frame.sample(frac=1.0, random_state=perm_seed % (2**32 - 1))
    a, b = metrics.run_metrics(frame, building), metrics.run_metrics(shuffled, building)
    assert a == pytest.approx(b, rel=1e-12, nan_ok=True)
    assert a["wmare_k"] >= abs(a["wmre_k"]) - 1e-12
    pd.testing.assert_frame_equal(metrics.monthly_metrics(frame, building),
                                  metrics.monthly_metrics(shuffled, building), rtol=1e-12)
    ka, kb = metrics.energy_kpis(frame, building), metrics.energy_kpis(shuffled, building)
    assert ka == pytest.approx(kb, rel=1e-12)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_steps=st.integers(2, 300))
def test_monthly_totals_add_up_to_the_run(building, seed, n_steps) -> None:
    frame = make_run_frame(building, start_local="2023-03-30 12:00", n_steps=n_steps,
                           warmup_steps=1, seed=seed)
    monthly = metrics.monthly_energy(frame, building)
    total = metrics.energy_kpis(frame, building)
    assert monthly["grid_import_kwh"].sum() == pytest.approx(total["grid_import_kwh"])
    assert total["peak_import_kw"] == pytest.approx(monthly["peak_import_kw"].max())
    r = metrics.ware_frame(frame, building)
    per_month = metrics.monthly_metrics(frame, building)
    weighted = (per_month["wmare_k"].fillna(0) * per_month["n_error_steps"]).sum()
    assert weighted / max(len(r), 1) == pytest.approx(
        r["ware_k"].mean() if len(r) else 0.0, rel=1e-9, abs=1e-15)
