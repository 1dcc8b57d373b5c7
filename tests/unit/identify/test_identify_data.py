"""The identification frame, periods, windows, the run reader's alignment and the YAML output."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pandas as pd
import pytest

from services.orchestrator.run.identify import (
    Period,
    building_yaml,
    frame_columns,
    frame_from_run_columns,
    parse_period,
    series_from_frame,
    transitions_in,
    windows_in,
    zone_columns,
)
from shared.building import Building, load_building
from shared.errors import InvalidInput

T0 = pd.Timestamp("2023-03-01 00:00", tz="UTC")


def _frame(building: Building, n_rows: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    cols = frame_columns(building)
    frame = pd.DataFrame(rng.normal(20, 1, (n_rows, len(cols) - 1)), columns=cols[1:])
    frame.insert(0, "time_utc", T0 + pd.to_timedelta(np.arange(n_rows) * 30, unit="min"))
    return frame


def test_a_frame_goes_on_the_grid_and_gaps_break_transitions(building: Building) -> None:
    frame = _frame(building, 10).drop(index=[4]).sample(frac=1, random_state=1)  # unsorted
    frame.loc[frame.index == 7, "q_cool_kw_3"] = np.nan
    s = series_from_frame(frame, building)
    assert len(s) == 10 and s.time_utc[0] == T0
    assert np.isnan(s.theta_degc[4]).all()
    # transitions k → k+1: not out of the missing row 4 or into it, not with the missing input
    # at 7, not from the last row
    assert list(np.flatnonzero(s.transition_ok())) == [0, 1, 2, 5, 6, 8]
    whole = Period(T0, T0 + pd.Timedelta(hours=5))
    assert list(transitions_in(s, whole)) == [0, 1, 2, 5, 6, 8]
    # a period ending at row 6's time holds transitions that end by then
    part = Period(T0, T0 + pd.Timedelta(hours=3))
    assert list(transitions_in(s, part)) == [0, 1, 2, 5]
    # 2-step windows need two usable transitions in a row: 0, 1, 5 (not 2: 3 is not usable)
    assert list(windows_in(s, whole, 2)) == [0, 1, 5]
    assert list(windows_in(s, whole, 2, stride=2)) == [0, 5]
    assert list(windows_in(s, whole, 3)) == [0]


def test_warmup_rows_start_no_transition(building: Building) -> None:
    frame = _frame(building, 6)
    frame["warmup"] = ["true", "true", "false", "false", "false", "false"]
    s = series_from_frame(frame, building)
    assert list(np.flatnonzero(s.transition_ok())) == [2, 3, 4]
    frame["warmup"] = ["maybe"] * 6
    with pytest.raises(InvalidInput, match="warmup"):
        series_from_frame(frame, building)


@pytest.mark.parametrize(("change", "message"), [
    (lambda f: f.drop(columns=["theta_degc_9", "q_heat_kw_7"]), "lacks columns: theta_degc_9"),
    (lambda f: f.iloc[0:0], "no rows"),
    (lambda f: f.assign(time_utc=f["time_utc"] + pd.to_timedelta(
        [0, 0, 7, 0, 0, 0], unit="min")), "grid"),
    (lambda f: f.assign(time_utc=[f["time_utc"][0]] * 2 + list(f["time_utc"][2:])), "twice"),
    (lambda f: f.assign(time_utc=["yesterday"] * 6), "ISO 8601"),
    (lambda f: f.assign(theta_air_degc=["warm"] * 6), "not a number"),
    (lambda f: f.assign(theta_air_degc=[np.inf] * 6), "infinite"),
])
def test_bad_frames_are_refused_with_a_reason(building: Building, change, message) -> None:
    with pytest.raises(InvalidInput, match=message):
        series_from_frame(change(_frame(building, 6)), building)


def test_periods_parse_in_the_buildings_time_zone() -> None:
    p = parse_period("2023-01-02..2023-01-09", "Europe/Berlin")
    assert p.start_utc == pd.Timestamp("2023-01-01 23:00", tz="UTC")
    assert p.end_utc == pd.Timestamp("2023-01-08 23:00", tz="UTC")
    q = parse_period("2023-07-01T00:00+00:00..2023-07-02", "Europe/Berlin")
    assert q.start_utc == pd.Timestamp("2023-07-01", tz="UTC")
    assert q.end_utc == pd.Timestamp("2023-07-01 22:00", tz="UTC")   # CEST
    assert p.overlaps(Period(p.end_utc - pd.Timedelta(minutes=30), q.end_utc))
    assert not p.overlaps(Period(p.end_utc, q.end_utc))
    for bad in ("2023-01-02", "2023-01-09..2023-01-02", "x..2023-01-02", "..2023-01-02"):
        with pytest.raises(InvalidInput, match="period"):
            parse_period(bad, "UTC")


def _run_columns(building: Building, n: int) -> pd.DataFrame:
    """A columnar read as the datastore returns it: record k holds what was delivered over
    k−1 → k (here: the plan of k−1 plus 1 kW), the plan of k, and flags."""
    nz, nb = building.n_zones, len(building.building_idx)
    rng = np.random.default_rng(4)
    cols = pd.DataFrame({"step": np.arange(n),
                         "time_utc": T0 + pd.to_timedelta(np.arange(n) * 30, unit="min"),
                         "warmup": [True] + [False] * (n - 1),
                         "theta_air_degc": rng.normal(5, 1, n)})
    theta = rng.normal(21, 1, (n, nz))
    plan_h, plan_c = rng.uniform(0, 50, (n, nb)), -rng.uniform(0, 20, (n, nz))
    cols[zone_columns("theta_degc", nz)] = theta
    cols[zone_columns("q_heat_kw", nb)] = plan_h
    cols[zone_columns("q_cool_kw", nz)] = plan_c
    deliv_h = np.vstack([np.full((1, nb), np.nan), plan_h[:-1] + 1.0])
    deliv_c = np.vstack([np.full((1, nz), np.nan), plan_c[:-1] + 1.0])
    cols[zone_columns("delivered_q_heat_kw", nb)] = deliv_h
    cols[zone_columns("delivered_q_cool_kw", nz)] = deliv_c
    cols["cost_terms"] = [json.dumps({"state_not_good": 1.0} if k == 2 else {})
                          for k in range(n)]
    cols["degraded"] = [["residual_planned_inputs: delivered values not good"] if k == 4
                        else [] for k in range(n)]
    return cols


def test_the_run_reader_takes_the_inputs_delivered_over_each_step(building: Building) -> None:
    nz, nb = building.n_zones, len(building.building_idx)
    cols = _run_columns(building, 8)
    cols = cols[cols["step"] != 6]          # a missing record
    frame = frame_from_run_columns(cols.sample(frac=1, random_state=2), building)
    assert list(frame.columns[:len(frame_columns(building))]) == frame_columns(building)
    plan_h = cols[zone_columns("q_heat_kw", nb)].to_numpy()
    got_h = frame[zone_columns("q_heat_kw", nb)].to_numpy()
    # rows 0, 1, 2, 4 → record k+1's delivered (the plan + 1); row 3: record 4 flags its
    # delivered values, row 5: record 6 is missing, row 7: the last → the plan
    np.testing.assert_allclose(got_h[[0, 1, 2, 4]], plan_h[[0, 1, 2, 4]] + 1.0)
    np.testing.assert_allclose(got_h[[3, 5, 6]], plan_h[[3, 5, 6]])
    got_c = frame[zone_columns("q_cool_kw", nz)].to_numpy()
    plan_c = cols[zone_columns("q_cool_kw", nz)].to_numpy()
    np.testing.assert_allclose(got_c[0], plan_c[0] + 1.0)
    # the state flagged not good is no data
    assert np.isnan(frame[zone_columns("theta_degc", nz)].to_numpy()[2]).all()
    s = series_from_frame(frame, building)
    # step 0 is warm-up, 1 → 2 and 2 → 3 touch the bad state, 5 → 6 and 6 → 7 the missing one
    assert list(np.flatnonzero(s.transition_ok())) == [3, 4]


def test_the_written_description_loads_with_its_provenance(building: Building,
                                                           tmp_path) -> None:
    changed = building.model_copy(update={"version": "1.0.0+id.abc", "provenance": {
        "source": {"kind": "csv", "sha256": "00" * 32}, "fit": {"rmse_k": 0.01}}})
    path = tmp_path / "b.yaml"
    path.write_text(building_yaml(changed))
    loaded = load_building(path)
    assert loaded == changed
    assert loaded.provenance == {"source": {"kind": "csv", "sha256": "00" * 32},
                                 "fit": {"rmse_k": 0.01}}
    assert loaded.fingerprint() != building.fingerprint()


def test_a_description_without_provenance_keeps_its_fingerprint(building: Building) -> None:
    """Runs record the fingerprint: the new optional field must not change it."""
    building = building.model_copy(update={"provenance": None})
    data = building.model_dump(mode="json")
    assert data.pop("provenance") is None
    blob = json.dumps(data, sort_keys=True).encode()
    assert building.fingerprint() == hashlib.sha256(blob).hexdigest()[:16]
