"""Selections → windows (DESIGN §6 S1–S5), row selection, hold-out, fingerprint, recovery."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pandas as pd
import pytest

from services.estimator.sources import InMemoryTrainingSource
from services.estimator.synthetic import synthetic_features, synthetic_run, true_residual
from services.estimator.training import (
    data_fingerprint,
    dataset_from_training_data,
    group_layout,
    holdout_split,
    resolve_selections,
    select_rows,
    server_features,
    train_groups,
)
from shared.building import load_building
from shared.errors import EmptySelection, InvalidInput
from shared.schemas.datastore import TrainingQuery
from shared.schemas.estimator import (
    BUILDING_FEATURES,
    LinearSpec,
    Selection,
    TrainRequest,
    XGBoostSpec,
)

TZ = "Europe/Berlin"
B = load_building()


def utc(*a: int) -> datetime:
    return datetime(*a, tzinfo=UTC)


def test_layout_comes_from_the_description() -> None:
    layout = group_layout(B)
    assert layout["building"] == (list(BUILDING_FEATURES), B.building_idx.tolist())
    assert layout["server"][1] == B.server_idx.tolist()
    assert server_features(B) == ["p_dem_kw", "theta_air_degc"] + [
        f"p_server_{j + 1}_kw" for j in range(len(B.server_idx))]


def test_rolling_window_counts_calendar_months_in_local_time() -> None:
    # S3 retrained at 1 March 2023 00:00 Berlin (= 28 Feb 23:00 UTC), last 12 months:
    # from 1 March 2022 00:00 Berlin (= 28 Feb 2022 23:00 UTC) to as_of.
    as_of = utc(2023, 2, 28, 23)
    prior = Selection(run_id="s0-2022", last_months=12)
    own = Selection(run_id="s3-2023", end_utc=as_of, last_months=12)
    r = resolve_selections([prior, own], as_of, TZ)
    assert r[0].start_utc == utc(2022, 2, 28, 23) and r[0].end_utc == as_of
    assert r[1].start_utc == utc(2022, 2, 28, 23) and r[1].end_utc == as_of
    assert all(s.last_months is None for s in r)
    # summer time: 1 Aug 2023 00:00 CEST − 2 months = 1 Jun 00:00 CEST (22:00 UTC the day before)
    r = resolve_selections([Selection(run_id="x", last_months=2)], utc(2023, 7, 31, 22), TZ)
    assert r[0].start_utc == utc(2023, 5, 31, 22)
    # 31 March − 1 month → 28 February (clipped), local midnight
    r = resolve_selections([Selection(run_id="x", last_months=1)], utc(2023, 3, 30, 22), TZ)
    assert r[0].start_utc == utc(2023, 2, 27, 23)


def test_windows_without_rolling_are_kept_whole() -> None:
    # S2: own run so far + whole S0 of Y−1; S5: the whole S0 run of Y even when as_of is 1 Jan Y
    as_of = utc(2022, 12, 31, 23)
    s2 = resolve_selections([Selection(run_id="s0-2022"),
                             Selection(run_id="s2-2023", end_utc=as_of)], as_of, TZ)
    assert s2[0].start_utc is None and s2[0].end_utc is None
    assert s2[1].end_utc == as_of
    s5 = resolve_selections([Selection(run_id="s0-2023")], as_of, TZ)
    assert s5[0].end_utc is None


def test_rolling_window_needs_as_of() -> None:
    with pytest.raises(InvalidInput):
        resolve_selections([Selection(run_id="x", last_months=3)], None, TZ)
    with pytest.raises(ValueError, match="as_of"):
        TrainRequest(selections=[Selection(run_id="x", last_months=3)])


@pytest.fixture(scope="module")
def source() -> InMemoryTrainingSource:
    return InMemoryTrainingSource({
        "a": synthetic_run(B, utc(2022, 1, 1), 20 * 48, seed=1),
        "b": synthetic_run(B, utc(2022, 1, 15), 20 * 48, seed=2),
    })


def _rows(source: InMemoryTrainingSource, sels: list[Selection]):
    ds, dropped = dataset_from_training_data(source.training_data(TrainingQuery(selections=sels)), B)
    return select_rows(ds, sels), dropped


def test_rows_of_overlapping_selections_count_once_sorted_by_time(source) -> None:
    sels = [Selection(run_id="a", end_utc=utc(2022, 1, 11)),
            Selection(run_id="a", start_utc=utc(2022, 1, 6), end_utc=utc(2022, 1, 16)),
            Selection(run_id="b")]
    ds, dropped = _rows(source, sels)
    assert dropped == 0
    assert (ds.run_id == "a").sum() == 15 * 48   # 1–16 Jan, half-open, overlap counted once
    assert (ds.run_id == "b").sum() == 20 * 48
    assert np.all(np.diff(ds.time_ns) >= 0)


def test_a_selection_without_rows_is_an_error(source) -> None:
    with pytest.raises(EmptySelection):
        _rows(source, [Selection(run_id="a"), Selection(run_id="no-such-run")])
    with pytest.raises(EmptySelection):
        _rows(source, [Selection(run_id="a", start_utc=utc(2023, 1, 1))])


def test_non_finite_rows_are_dropped() -> None:
    df = synthetic_run(B, utc(2022, 1, 1), 100, seed=3)
    df.loc[5, "eps_2"] = np.nan
    df.loc[7, "p_dem_kw"] = np.inf
    src = InMemoryTrainingSource({"a": df})
    ds, dropped = _rows(src, [Selection(run_id="a")])
    assert dropped == 2 and ds.n_rows == 98


def test_missing_columns_are_reported() -> None:
    df = synthetic_run(B, utc(2022, 1, 1), 10, seed=3).drop(columns=["eps_9"])
    data = InMemoryTrainingSource({"a": df}).training_data(
        TrainingQuery(selections=[Selection(run_id="a")]))
    with pytest.raises(InvalidInput, match="eps_9"):
        dataset_from_training_data(data, B)


def test_fingerprint_identifies_the_rows(source) -> None:
    ds, _ = _rows(source, [Selection(run_id="a")])
    feats = sorted({f for fs, _ in group_layout(B).values() for f in fs})
    fp = data_fingerprint(ds, feats)
    assert fp == data_fingerprint(ds, feats) and len(fp) == 64
    assert fp != data_fingerprint(ds.take(np.arange(ds.n_rows - 1)), feats)
    eps = ds.eps.copy()
    eps[3, 0] += 1e-9
    changed = type(ds)(ds.run_id, ds.step, ds.time_ns, ds.features, eps)
    assert fp != data_fingerprint(changed, feats)


def test_holdout_is_the_newest_tail() -> None:
    tr, ho = holdout_split(100, 0.2)
    assert tr.tolist() == list(range(80)) and ho.tolist() == list(range(80, 100))
    assert holdout_split(100, 0.0)[1].size == 0
    assert holdout_split(2, 0.5)[1].size == 0  # too few rows to hold any out


def test_learned_estimator_recovers_the_known_residual() -> None:
    """120 days, noise σ = 5 mK: ε̃ against the noise-free function on new weather and loads.

    Stated error: building zones (XGBoost) MAE ≤ 10 mK and ≤ 10 % of the residual's mean
    absolute deviation; server zones (linear regression, the true function is linear) ≤ 0.5 mK.
    """
    n = 120 * 48
    src = InMemoryTrainingSource({"r": synthetic_run(B, utc(2022, 3, 1), n, seed=21,
                                                     noise_k=0.005)})
    sels = [Selection(run_id="r")]
    ds, _ = _rows(src, sels)
    req = TrainRequest(selections=sels, building=XGBoostSpec(), server=LinearSpec(),
                       holdout_fraction=0.2)
    groups, n_fit, n_hold = train_groups(ds, req, B)
    assert (n_fit, n_hold) == (n - n // 5, n // 5)
    _, test = synthetic_features(B, utc(2022, 3, 1), n, seed=777)
    truth = true_residual(B, test)
    for g in groups:
        X = np.column_stack([test[f] for f in g.features])
        err = np.abs(g.regressor.predict(X) - truth[:, g.zone_idx]).mean(axis=0)
        if g.group == "building":
            mad = np.abs(truth[:, g.zone_idx] - truth[:, g.zone_idx].mean(axis=0)).mean(axis=0)
            assert np.all(err <= 0.010), err
            assert np.all(err <= 0.10 * mad), (err, mad)
        else:
            assert np.all(err <= 0.0005), err
        assert g.holdout_mae_k is not None and len(g.holdout_mae_k) == len(g.zone_idx)
        # the hold-out error cannot beat the noise floor (MAE of N(0, σ) = σ·√(2/π))
        assert min(g.holdout_mae_k) >= 0.9 * 0.005 * np.sqrt(2 / np.pi)


def test_occupancy_and_sun_drive_the_synthetic_residual() -> None:
    cols = synthetic_features(B, utc(2022, 6, 6), 48, seed=0)[1]  # a Monday in June
    eps = true_residual(B, cols)
    tod = pd.Series(cols["tod_h"])
    night = eps[(tod < 5).to_numpy(), 0]
    noon = eps[((tod > 11) & (tod < 13)).to_numpy(), 0]
    assert noon.mean() > night.mean() + 0.1
