"""Data sets on disk: determinism, integrity, spans across years (DESIGN §4)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pandas as pd
import pytest

from shared.boundary import store as boundary_store
from shared.boundary.build import build_year
from shared.boundary.store import (
    DatasetMeta,
    clear_cache,
    dataset_name,
    load_span,
    load_year,
    parquet_bytes,
)
from shared.errors import Conflict, CorruptArtifact, InvalidInput, NotFound

NAME = "synthetic-seed42"


def test_dataset_name():
    assert dataset_name(42) == NAME


def test_same_year_and_seed_give_byte_identical_files(year_2023, data_dir, building):
    stored = (data_dir / "datasets" / NAME / "2023.parquet").read_bytes()
    again = parquet_bytes(build_year(2023, 42, building))
    assert hashlib.sha256(again).hexdigest() == hashlib.sha256(stored).hexdigest()
    assert year_2023[1].sha256 == hashlib.sha256(stored).hexdigest()


def test_different_years_and_seeds_differ(year_2023, year_2022, building):
    a = year_2023[0]["theta_air_degc"].to_numpy()
    b = year_2022[0]["theta_air_degc"].to_numpy()
    assert np.abs(a - b[: a.size]).mean() > 1.0
    other = build_year(2023, 43, building)
    assert np.abs(other["theta_air_degc"].to_numpy() - a).mean() > 1.0
    assert not np.allclose(other["p_dem_kw"], year_2023[0]["p_dem_kw"])


def test_metadata(year_2023, data_dir, building):
    meta = year_2023[1]
    raw = json.loads((data_dir / "datasets" / NAME / "2023.json").read_text())
    assert DatasetMeta.model_validate(raw) == meta
    assert (meta.name, meta.year, meta.seed, meta.kind) == (NAME, 2023, 42, "synthetic")
    assert meta.building_fingerprint == building.fingerprint()
    assert meta.columns["p_dem_kw"] == "kW" and meta.columns["theta_air_degc"] == "degC"
    assert list(meta.columns) == list(year_2023[0].columns)
    assert meta.rows == 17520
    assert meta.theta_air_mean_degc == pytest.approx(year_2023[0].theta_air_degc.mean(),
                                                     abs=0.05)
    assert 7.0 < meta.theta_air_amplitude_k < 11.0
    assert set(meta.sources) >= {"weather", "load", "pv"}


def test_round_trip_keeps_types(year_2023):
    df = year_2023[0]
    assert str(df.index.tz) == "UTC" and df.index.name == "time_utc"
    assert df["is_workday"].dtype == bool and df["dow"].dtype.kind == "i"


def test_span_across_a_year_boundary_is_continuous(year_2023, year_2022, data_dir, building):
    start = pd.Timestamp("2022-12-25 00:00", tz="Europe/Berlin").tz_convert("UTC")
    end = pd.Timestamp("2023-01-02 00:00", tz="Europe/Berlin").tz_convert("UTC")
    span = load_span(NAME, start, end, data_dir, building=building)
    assert len(span) == 8 * 48
    assert span.index[0] == start and span.index[-1] == end - pd.Timedelta(minutes=30)
    assert (np.diff(span.index.as_unit("s").asi8) == 1800).all()
    # the weather chain runs on over New Year: the jump is no larger than elsewhere
    dtheta = np.abs(np.diff(span.theta_air_degc.to_numpy()))
    boundary = span.index.get_loc(pd.Timestamp("2022-12-31 23:00", tz="UTC"))
    assert dtheta[boundary - 1] <= np.percentile(dtheta, 99)
    # so do the load noise and the server drift and noise
    for col in ("p_dem_kw", "p_server_1_kw", "p_server_2_kw"):
        step = np.abs(np.diff(span[col].to_numpy()))
        assert step[boundary - 1] <= np.percentile(step, 99), col


def test_span_is_served_from_the_cache(year_2023, year_2022, data_dir, building,
                                       monkeypatch):
    start = pd.Timestamp("2022-12-25", tz="UTC")
    end = pd.Timestamp("2023-01-02", tz="UTC")
    first = load_span(NAME, start, end, data_dir, building=building)

    def not_again(*args: object, **kwargs: object) -> None:
        raise AssertionError("a cached year was read or built again")

    # a cached span reads no parquet file and builds no year (not timed: a bar on its speed
    # would measure the machine)
    monkeypatch.setattr(boundary_store, "_read", not_again)
    monkeypatch.setattr(boundary_store, "build_year", not_again)
    for _ in range(5):
        pd.testing.assert_frame_equal(load_span(NAME, start, end, data_dir, building=building),
                                      first)


def test_span_rejects_naive_and_empty(data_dir):
    with pytest.raises(InvalidInput):
        load_span(NAME, pd.Timestamp("2023-01-01"), pd.Timestamp("2023-01-02"), data_dir)
    t = pd.Timestamp("2023-01-01", tz="UTC")
    with pytest.raises(InvalidInput):
        load_span(NAME, t, t, data_dir)


def test_tampered_file_is_rejected(year_2023, data_dir, tmp_path, building):
    folder = tmp_path / "datasets" / NAME
    folder.mkdir(parents=True)
    src = data_dir / "datasets" / NAME
    data = bytearray((src / "2023.parquet").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (folder / "2023.parquet").write_bytes(bytes(data))
    (folder / "2023.json").write_text((src / "2023.json").read_text())
    clear_cache()
    with pytest.raises(CorruptArtifact, match="does not match its metadata"):
        load_year(NAME, 2023, tmp_path, building=building)


def test_a_building_with_other_zones_conflicts(year_2023, data_dir, building):
    zones = [z for z in building.zones if z.name != "server_2"]
    couplings = [c for c in building.couplings if "server_2" not in (c.a, c.b)]
    other = building.model_copy(update={
        "zones": zones, "couplings": couplings,
        "plant": building.plant.model_copy(update={"server_loads_mean_kw": [30.0]}),
        "initial_state": building.initial_state.model_copy(
            update={"theta_degc": building.initial_state.theta_degc[:-1]})})
    with pytest.raises(Conflict, match="another building description"):
        load_year(NAME, 2023, data_dir, building=other)


def test_unknown_names(tmp_path, building):
    with pytest.raises(NotFound):
        load_year("measured-site", 2023, tmp_path, building=building)
    with pytest.raises(NotFound):
        load_year(NAME, 2023, tmp_path, building=building, build_missing=False)
    with pytest.raises(InvalidInput):
        load_year("../etc", 2023, tmp_path, building=building)
