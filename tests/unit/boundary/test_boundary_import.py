"""Importing measurements (DESIGN §4): completion rules and rejections that name the fault."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from shared.boundary.cli import app
from shared.boundary.importer import import_csv, read_measurements
from shared.boundary.store import load_year
from shared.errors import InvalidInput

REQUIRED = ["theta_air_degc", "p_dem_kw", "p_server_1_kw", "p_server_2_kw", "p_pv_kw"]


@pytest.fixture(scope="module")
def measured(year_2023) -> pd.DataFrame:
    df = year_2023[0]
    out = df[REQUIRED].copy()
    out.insert(0, "time_utc", df.index.strftime("%Y-%m-%dT%H:%M:%SZ"))
    return out.reset_index(drop=True)


def _write(df: pd.DataFrame, path: Path) -> Path:
    df.to_csv(path, index=False)
    return path


def test_minimal_import_is_completed_and_stored(measured, tmp_path, building, year_2023):
    meta = import_csv(_write(measured, tmp_path / "m.csv"), "site-a", 2023, tmp_path, building)
    df, meta2 = load_year("site-a", 2023, tmp_path, building=building)
    assert meta2 == meta and meta.kind == "imported" and meta.seed is None
    assert list(df.columns) == list(year_2023[0].columns)
    np.testing.assert_allclose(df.p_dem_kw, year_2023[0].p_dem_kw)
    assert set(meta.absent_columns) >= {"ghi_w_m2", "cloud_okta", "wind_m_s",
                                        "irr_facade_office_south_w_m2"}
    assert df.ghi_w_m2.isna().all()
    # filled by the documented rules
    np.testing.assert_allclose(df.theta_ground_degc, year_2023[0].theta_ground_degc,
                               atol=1e-9)
    np.testing.assert_array_equal(df.is_holiday, year_2023[0].is_holiday)
    assert df.occupancy.between(0, 1).all() and "occupancy" in meta.sources


def test_ghi_only_is_decomposed(measured, tmp_path, building, year_2023):
    m = measured.copy()
    m["ghi_w_m2"] = year_2023[0].ghi_w_m2.to_numpy()
    df, absent, sources = read_measurements(_write(m, tmp_path / "g.csv"), 2023, building)
    np.testing.assert_allclose(df.dir_hor_w_m2 + df.dif_hor_w_m2, df.ghi_w_m2, atol=1e-9)
    assert (df.dif_hor_w_m2 >= 0).all() and (df.dir_hor_w_m2 >= -1e-9).all()
    assert "irradiance" in sources and "ghi_w_m2" not in absent
    assert df["irr_facade_office_south_w_m2"].notna().all()


def _rejects(df: pd.DataFrame, tmp_path: Path, building, *needles: str) -> InvalidInput:
    with pytest.raises(InvalidInput) as info:
        read_measurements(_write(df, tmp_path / "bad.csv"), 2023, building)
    for needle in needles:
        assert needle in info.value.detail
    return info.value


def test_missing_column(measured, tmp_path, building):
    err = _rejects(measured.drop(columns="p_server_2_kw"), tmp_path, building,
                   "missing required columns", "p_server_2_kw")
    assert err.extra["missing"] == ["p_server_2_kw"]


def test_unknown_column(measured, tmp_path, building):
    _rejects(measured.assign(p_dem_total=1.0), tmp_path, building, "unknown columns",
             "p_dem_total")


def test_gap(measured, tmp_path, building):
    _rejects(measured.drop(index=[100, 101]), tmp_path, building, "gap", "2 half-hours",
             "2023-01-03T01:00:00+00:00")


def test_duplicate(measured, tmp_path, building):
    dup = pd.concat([measured.iloc[:11], measured.iloc[10:]], ignore_index=True)
    _rejects(dup, tmp_path, building, "duplicate", "2023-01-01T04:00:00+00:00")


def test_temperature_out_of_range(measured, tmp_path, building):
    m = measured.copy()
    m.loc[500, "theta_air_degc"] = 55.0
    err = _rejects(m, tmp_path, building, "theta_air_degc", "outside [-40, 50]", "row 502",
                   m.loc[500, "time_utc"][:16])
    assert err.extra["field"] == "theta_air_degc"


def test_negative_pv(measured, tmp_path, building):
    m = measured.copy()
    m.loc[[7, 9], "p_pv_kw"] = -3.0
    _rejects(m, tmp_path, building, "p_pv_kw", "row 9", "row 11")


def test_positive_demand_and_servers_larger_than_total(measured, tmp_path, building):
    m = measured.copy()
    m.loc[3, "p_dem_kw"] = 10.0
    _rejects(m, tmp_path, building, "p_dem_kw", "row 5")
    m = measured.copy()
    m.loc[3, "p_dem_kw"] = -20.0
    _rejects(m, tmp_path, building, "p_dem_kw", "smaller than the server loads")


def test_missing_value_and_bad_time(measured, tmp_path, building):
    m = measured.copy()
    m.loc[42, "p_server_1_kw"] = np.nan
    _rejects(m, tmp_path, building, "p_server_1_kw", "missing or non-numeric", "row 44")
    m = measured.copy()
    m.loc[0, "time_utc"] = "yesterday"
    _rejects(m, tmp_path, building, "time_utc")


def test_wrong_year(measured, tmp_path, building):
    with pytest.raises(InvalidInput, match="not half-hours of local year 2022"):
        read_measurements(_write(measured, tmp_path / "y.csv"), 2022, building)


def test_synthetic_names_are_reserved(measured, tmp_path, building):
    with pytest.raises(InvalidInput, match="reserved"):
        import_csv(_write(measured, tmp_path / "r.csv"), "synthetic-seed1", 2023, tmp_path,
                   building)


def test_cli_build_show_import(measured, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["import", "--help"], terminal_width=200)
    assert res.exit_code == 0
    for col in ("time_utc", "theta_air_degc", "p_server_", "p_pv_kw", "ghi_w_m2"):
        assert col in res.output
    res = runner.invoke(app, ["build", "--year", "2023", "--seed", "42",
                              "--data-dir", str(tmp_path)], terminal_width=200)
    assert res.exit_code == 0, res.output
    assert "PV yield" in res.output and "mean 250.0 kW" in res.output
    res = runner.invoke(app, ["show", "synthetic-seed42", "2023", "--data-dir", str(tmp_path)],
                        terminal_width=200)
    assert res.exit_code == 0 and "TRY ref" in res.output
    bad = measured.drop(columns="p_pv_kw")
    path = _write(bad, tmp_path / "bad.csv")
    res = runner.invoke(app, ["import", str(path), "--name", "site-b", "--year", "2023",
                              "--data-dir", str(tmp_path)], terminal_width=200)
    assert res.exit_code == 2 and "p_pv_kw" in res.output
    res = runner.invoke(app, ["show", "nothing", "2023", "--data-dir", str(tmp_path)])
    assert res.exit_code == 2 and "not_found" in res.output
