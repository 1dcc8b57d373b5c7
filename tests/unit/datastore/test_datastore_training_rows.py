"""Training rows (DESIGN §5) and calendar-month windows, against hand calculations."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np

from services.datastore.training import StepArrays, months_before, training_rows


def _arrays(steps, warmup, residual_present):
    n = len(steps)
    theta = np.array([10.0 + k for k in steps])  # θ_air(k) = 10 + k: lags are easy to check
    residual = np.array([[k + 0.1, k + 0.2] for k in steps])
    residual[~np.asarray(residual_present)] = np.nan
    return StepArrays(
        step=np.asarray(steps), time_utc_us=np.asarray(steps) * 1800 * 10**6,
        warmup=np.asarray(warmup), theta_air_degc=theta, p_dem_kw=-np.asarray(steps, float),
        p_server_kw=np.column_stack([np.full(n, -1.0), np.full(n, -2.0)]),
        tod_h=(np.asarray(steps) * 0.5) % 24, dow=np.zeros(n),
        residual_prev=residual, has_residual=np.asarray(residual_present),
        content_hash=np.asarray([f"h{k}" for k in steps], dtype=object))


def test_rows_targets_and_exclusions_by_hand():
    steps = [0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12]  # step 7 missing
    warmup = [k < 3 for k in steps]
    present = [k not in (0, 11) for k in steps]       # no residual in steps 0 and 11
    rows = training_rows(_arrays(steps, warmup, present), None, None)
    # j=0..2 warm-up; 3..5 in; 6: no j+1 = 7; 8, 9: lags need 7; 10: step 11 has no
    # residual; 11 in (lags 10, 9; target from 12); 12: no step 13
    assert rows.step.tolist() == [3, 4, 5, 11]
    np.testing.assert_array_equal(rows.features["theta_air_lag1_degc"], [12.0, 13.0, 14.0, 20.0])
    np.testing.assert_array_equal(rows.features["theta_air_lag2_degc"], [11.0, 12.0, 13.0, 19.0])
    np.testing.assert_array_equal(rows.features["theta_air_degc"], [13.0, 14.0, 15.0, 21.0])
    np.testing.assert_array_equal(rows.features["p_server_2_kw"], [-2.0] * 4)
    np.testing.assert_array_equal(rows.features["tod_h"], [1.5, 2.0, 2.5, 5.5])
    # ε(j) is the residual_prev stored with step j+1
    np.testing.assert_array_equal(rows.eps, [[4.1, 4.2], [5.1, 5.2], [6.1, 6.2], [12.1, 12.2]])
    assert rows.hashes == ["h3h4", "h4h5", "h5h6", "h11h12"]


def test_time_window_is_half_open_on_step_j():
    steps = list(range(20))
    rows = training_rows(_arrays(steps, [False] * 20, [True] * 20),
                         start_us=5 * 1800 * 10**6, end_us=9 * 1800 * 10**6)
    assert rows.step.tolist() == [5, 6, 7, 8]
    none = training_rows(_arrays([0, 1], [False] * 2, [True] * 2), None, None)
    assert none.step.size == 0 and none.eps.shape == (0, 2)


def test_months_before_counts_local_calendar_months():
    # 1 March 2023 00:00 Berlin (CET, UTC+1) − 12 months = 1 March 2022 00:00 CET
    as_of = datetime(2023, 2, 28, 23, tzinfo=UTC)
    assert months_before(as_of, 12, "Europe/Berlin").astimezone(UTC) == datetime(
        2022, 2, 28, 23, tzinfo=UTC)
    # 1 April 00:00 CEST (UTC+2) − 1 month = 1 March 00:00 CET (UTC+1): across the DST change
    as_of = datetime(2023, 3, 31, 22, tzinfo=UTC)
    assert months_before(as_of, 1, "Europe/Berlin").astimezone(UTC) == datetime(
        2023, 2, 28, 23, tzinfo=UTC)
    # day clipped to the month's end: 31 March − 1 month = 28 February
    assert months_before(datetime(2023, 3, 31, 12, tzinfo=UTC), 1, "UTC") == datetime(
        2023, 2, 28, 12, tzinfo=UTC)
    assert months_before(datetime(2023, 1, 15, tzinfo=UTC), 13, "UTC") == datetime(
        2021, 12, 15, tzinfo=UTC)
