"""POST /training-data against a hand-written reference of DESIGN §5's rows and targets."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from services.datastore.synthetic import synthetic_steps
from shared.errors import InvalidInput, NotFound
from shared.schemas.datastore import StepRecord, TrainingQuery
from shared.schemas.estimator import BUILDING_FEATURES, SERVER_FEATURES, Selection

START = datetime(2022, 1, 25, 23, 0, tzinfo=UTC)  # 26 January 00:00 in Berlin


def reference_rows(recs: dict[int, StepRecord], start: datetime | None,
                   end: datetime | None) -> list[dict]:
    """Row j: features from steps j, j−1, j−2; target ε(j) = residual_prev of step j+1."""
    rows = []
    for j in sorted(recs):
        r = recs[j]
        if r.warmup or (start is not None and r.time_utc < start) or (
                end is not None and r.time_utc >= end):
            continue
        p1, p2, n1 = recs.get(j - 1), recs.get(j - 2), recs.get(j + 1)
        if p1 is None or p2 is None or n1 is None or n1.residual_prev is None:
            continue
        row = {"step": j, "p_dem_kw": r.p_dem_kw, "theta_air_degc": r.theta_air_degc,
               "theta_air_lag1_degc": p1.theta_air_degc, "theta_air_lag2_degc": p2.theta_air_degc,
               "tod_h": r.tod_h, "dow": float(r.dow),
               "p_server_1_kw": r.p_server_kw[0], "p_server_2_kw": r.p_server_kw[1]}
        row.update({f"eps_{i + 1}": v for i, v in enumerate(n1.residual_prev)})
        rows.append(row)
    return rows


def _rows_of(data, run_id: str) -> list[dict]:
    cols = data.columns
    keys = [k for k in cols if k not in ("run_id", "time_utc")]
    return [{k: cols[k][i] for k in keys} for i in range(data.n_rows)
            if cols["run_id"][i] == run_id]


@pytest.fixture
def two_runs(client, make_run):
    a, b = make_run(), make_run(year=2023)
    recs_a = synthetic_steps(400, seed=11, start_utc=START, horizon=None, warmup_steps=20)
    recs_a[200] = recs_a[200].model_copy(update={"residual_prev": None})
    del recs_a[100]  # a gap: rows 99 (no target), 101 and 102 (no lags) drop out
    recs_b = synthetic_steps(120, seed=12, start_utc=START, horizon=None, warmup_steps=20)
    client.write_steps(a, recs_a)
    client.write_steps(b, recs_b)
    return (a, {r.step: r for r in recs_a}), (b, {r.step: r for r in recs_b})


def test_training_rows_match_reference(client, two_runs):
    (a, recs_a), (b, recs_b) = two_runs
    t1, t2 = recs_b[50].time_utc, recs_b[90].time_utc
    data = client.training_data(TrainingQuery(selections=[
        Selection(run_id=a), Selection(run_id=b, start_utc=t1, end_utc=t2)]))
    ref_a, ref_b = reference_rows(recs_a, None, None), reference_rows(recs_b, t1, t2)
    assert _rows_of(data, a) == ref_a
    assert _rows_of(data, b) == ref_b
    assert data.selection_rows == [len(ref_a), len(ref_b)]
    assert data.n_rows == len(ref_a) + len(ref_b)
    steps_a = [r["step"] for r in ref_a]
    assert steps_a[0] == 20 and 99 not in steps_a and 101 not in steps_a and 103 in steps_a
    assert 199 not in steps_a and 200 in steps_a and 398 in steps_a and 399 not in steps_a
    assert set(BUILDING_FEATURES) | set(SERVER_FEATURES) <= set(data.columns)
    assert data.columns["time_utc"][0] == recs_a[20].model_dump(mode="json")["time_utc"]
    assert len(data.fingerprint) == 64

    # the same data again gives the same fingerprint; overlapping selections give rows once
    again = client.training_data(TrainingQuery(selections=[
        Selection(run_id=a), Selection(run_id=b, start_utc=t1, end_utc=t2),
        Selection(run_id=a, end_utc=recs_a[60].time_utc)]))
    assert again.fingerprint == data.fingerprint
    assert again.selection_rows == [len(ref_a), len(ref_b), 0]


def test_training_last_months_window(client, two_runs):
    (a, recs_a), _ = two_runs
    # retraining at 1 Feb 2022 00:00 Berlin time over the last month
    as_of = datetime(2022, 1, 31, 23, 0, tzinfo=UTC)
    data = client.training_data(TrainingQuery(
        selections=[Selection(run_id=a, last_months=1)], as_of_utc=as_of))
    # 1 January 00:00 Berlin = 2021-12-31 23:00 UTC … as_of (exclusive)
    ref = reference_rows(recs_a, datetime(2021, 12, 31, 23, tzinfo=UTC), as_of)
    assert ref and _rows_of(data, a) == ref
    assert max(r["step"] for r in ref) == 6 * 48 - 1  # 26 Jan .. 31 Jan = 6 days
    # a window that ends before the run: no rows (the estimator decides what that means)
    early = client.training_data(TrainingQuery(
        selections=[Selection(run_id=a, last_months=1)],
        as_of_utc=datetime(2022, 1, 1, tzinfo=UTC)))
    assert early.n_rows == 0 and early.selection_rows == [0] and early.fingerprint == ""
    with pytest.raises(InvalidInput):
        client.training_data(TrainingQuery(selections=[Selection(run_id=a, last_months=2)]))
    with pytest.raises(InvalidInput):
        client.training_data(TrainingQuery(selections=[Selection(run_id=a, last_months=2)],
                                           as_of_utc=as_of, timezone="Mars/Olympus"))
    with pytest.raises(NotFound):
        client.training_data(TrainingQuery(selections=[Selection(run_id="no-such-run")]))
