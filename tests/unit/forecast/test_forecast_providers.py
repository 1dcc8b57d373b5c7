"""Forecast providers: the data set (as the twin serves it), CSV files, persistence."""

from __future__ import annotations

import os
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fastapi.testclient import TestClient

from services.twin.app import TwinPorts, create_app
from services.twin.settings import TwinSettings
from services.twin.synthetic import SyntheticBoundarySource, synthetic_frame
from shared.building import Building, load_building
from shared.clients.twin import TwinClient
from shared.errors import InvalidInput, Unavailable
from shared.forecast import ForecastSettings, build_provider
from shared.forecast.csv_file import FileForecast
from shared.forecast.dataset import DatasetForecast
from shared.forecast.persistence import PersistenceForecast
from shared.schemas.gateway import Measurement, PointQuality, Quality, SimulationCreate

START = datetime(2023, 3, 25, 12, 0, tzinfo=UTC)   # the day before the DST change
STEP = timedelta(minutes=30)


@pytest.fixture(scope="module")
def building() -> Building:
    return load_building()


def test_dataset_forecast_equals_the_twins(building, tmp_path):
    source = SyntheticBoundarySource(building, seed=7)
    settings = TwinSettings(data_dir=tmp_path, twin_engine="fake")
    app = create_app(settings, ports=TwinPorts.from_settings(settings, boundary_source=source))
    provider = DatasetForecast(tmp_path, "synthetic", building, source=source)
    with TestClient(app) as http:
        twin = TwinClient(http=http)
        sim = twin.create_simulation(SimulationCreate(dataset="synthetic", year=2023,
                                                      start_utc=START - 4 * STEP)).id
        for k in range(4):
            twin.put_inputs(sim, twin_inputs(building, k))
            twin.advance(sim, k)
        expected = twin.forecast(sim, 96)
    got = provider.forecast(START, 4, 96)
    assert got == expected      # same values, calendar (across the DST change) and past θ_air
    assert got.tod_h[25:27] == pytest.approx([1.5, 3.0])   # 02:00 CET is 03:00 CEST


def twin_inputs(building: Building, k: int):
    from shared.schemas.gateway import Inputs

    return Inputs(step=k, q_heat_kw=[0.0] * len(building.building_idx),
                  q_cool_kw=[0.0] * building.n_zones, p_bat_kw=0.0, p_chp_kw=0.0)


def test_dataset_forecast_refuses_off_grid_times_and_reports_missing_data(building, tmp_path):
    provider = DatasetForecast(tmp_path, "no-such-set", building)
    with pytest.raises(InvalidInput, match="step boundary"):
        provider.forecast(START + timedelta(minutes=7), 0, 4)
    with pytest.raises(InvalidInput, match="horizon"):
        provider.forecast(START, 0, 0)
    with pytest.raises(Unavailable, match="no-such-set"):
        provider.forecast(START, 0, 4)


# --- CSV files -------------------------------------------------------------------------------
def _frames(building: Building, start: datetime, n: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    f = synthetic_frame(building, pd.Timestamp(start), pd.Timestamp(start + n * STEP), seed=3)
    times = [t.isoformat() for t in f.index]
    weather = pd.DataFrame({"time_utc": times, "theta_air_degc": f["theta_air_degc"].to_numpy(),
                            "p_pv_kw": f["p_pv_kw"].to_numpy(), "comment": "x"})
    load = pd.DataFrame({"time_utc": times, "p_dem_kw": f["p_dem_kw"].to_numpy(),
                         "p_server_1_kw": f["p_server_1_kw"].to_numpy(),
                         "p_server_2_kw": f["p_server_2_kw"].to_numpy()})
    return weather, load


def _write(df: pd.DataFrame, path: Path) -> Path:
    df.to_csv(path, index=False)
    return path


def test_file_forecast_reads_weather_and_load_files(building, tmp_path):
    weather, load = _frames(building, START - 2 * STEP, 60)
    w, ld = _write(weather, tmp_path / "w.csv"), _write(load, tmp_path / "l.csv")
    provider = build_provider(ForecastSettings(forecast_source="file", forecast_weather_file=w,
                                               forecast_load_file=ld), building)
    assert isinstance(provider, FileForecast)
    fc = provider.forecast(START, 10, 48)
    np.testing.assert_allclose(fc.theta_air_degc, weather["theta_air_degc"].iloc[2:50])
    np.testing.assert_allclose(fc.theta_air_past_degc, weather["theta_air_degc"].iloc[0:2])
    np.testing.assert_allclose(fc.p_pv_kw, weather["p_pv_kw"].iloc[2:50])
    np.testing.assert_allclose(fc.p_dem_kw, load["p_dem_kw"].iloc[2:50])
    np.testing.assert_allclose(np.asarray(fc.p_server_kw)[:, 1], load["p_server_2_kw"].iloc[2:50])
    assert fc.start_step == 10 and fc.time_utc[0] == START
    with pytest.raises(Unavailable, match="no values for"):
        provider.forecast(START, 10, 59)   # beyond the files
    # one file with both groups works too, and naive times are UTC
    both = weather.merge(load, on="time_utc")
    both["time_utc"] = [t[:19] for t in both["time_utc"]]
    one = build_provider(ForecastSettings(forecast_source="file",
                                          forecast_weather_file=_write(both, tmp_path / "b.csv")),
                         building)
    assert one.forecast(START, 10, 48) == fc


@pytest.mark.parametrize("case, match", [
    ("missing_column", r"missing column\(s\) \['p_pv_kw'\]"),
    ("not_a_number", r"column 'theta_air_degc' is not a finite number at row 5"),
    ("off_grid", r"off the 1800 s grid at row 3"),
    ("duplicate", r"not strictly increasing .* at row 4"),
    ("too_hot", r"'theta_air_degc' outside -40 … 50 °C at row 2"),
    ("pv_negative", r"'p_pv_kw' outside 0 … .* kW"),
    ("bad_time", r"'time_utc' is not ISO 8601"),
])
def test_a_bad_weather_file_is_refused_naming_column_and_row(building, tmp_path, case, match):
    weather, load = _frames(building, START, 10)
    if case == "missing_column":
        weather = weather.drop(columns="p_pv_kw")
    elif case == "not_a_number":
        weather = weather.astype({"theta_air_degc": object})
        weather.loc[3, "theta_air_degc"] = "warm"
    elif case == "off_grid":
        weather.loc[1, "time_utc"] = (START + timedelta(minutes=40)).isoformat()
    elif case == "duplicate":
        weather.loc[2, "time_utc"] = weather.loc[1, "time_utc"]
    elif case == "too_hot":
        weather.loc[0, "theta_air_degc"] = 70.0
    elif case == "pv_negative":
        weather.loc[4, "p_pv_kw"] = -3.0
    elif case == "bad_time":
        weather.loc[4, "time_utc"] = "yesterday"
    with pytest.raises(InvalidInput, match=match) as err:
        FileForecast(_write(weather, tmp_path / "w.csv"), _write(load, tmp_path / "l.csv"),
                     building)
    assert "w.csv" in err.value.detail


def test_a_bad_load_file_is_refused(building, tmp_path):
    weather, load = _frames(building, START, 10)
    load.loc[2, "p_dem_kw"] = 5.0
    with pytest.raises(InvalidInput, match=r"'p_dem_kw' is positive"):
        FileForecast(_write(weather, tmp_path / "w.csv"), _write(load, tmp_path / "l.csv"), building)
    _, load = _frames(building, START, 10)
    load.loc[1, "p_dem_kw"] = -1.0     # less than the servers it includes
    with pytest.raises(InvalidInput, match="smaller in magnitude than the server loads"):
        FileForecast(_write(weather, tmp_path / "w.csv"), _write(load, tmp_path / "l.csv"), building)
    with pytest.raises(InvalidInput, match="no such forecast file"):
        FileForecast(tmp_path / "none.csv", tmp_path / "l.csv", building)
    with pytest.raises(InvalidInput, match="EMS_FORECAST_WEATHER_FILE"):
        build_provider(ForecastSettings(forecast_source="file"), building)


def test_a_changed_file_is_reread_and_an_invalid_change_keeps_the_old_one(building, tmp_path):
    weather, load = _frames(building, START, 10)
    w, ld = _write(weather, tmp_path / "w.csv"), _write(load, tmp_path / "l.csv")
    provider = FileForecast(w, ld, building)
    first = provider.forecast(START, 0, 4).theta_air_degc
    weather["theta_air_degc"] += 1.5
    _write(weather, w)
    os.utime(w, ns=(1, 10**18))      # a new modification time whatever the file system's grain
    np.testing.assert_allclose(provider.forecast(START, 0, 4).theta_air_degc,
                               np.asarray(first) + 1.5)
    assert provider.last_error is None
    weather = weather.astype({"theta_air_degc": object})
    weather.loc[0, "theta_air_degc"] = "broken"
    _write(weather, w)
    os.utime(w, ns=(1, 2 * 10**18))
    np.testing.assert_allclose(provider.forecast(START, 0, 4).theta_air_degc,
                               np.asarray(first) + 1.5)       # the previous contents stay
    assert "not a finite number" in (provider.last_error or "")


# --- persistence ---------------------------------------------------------------------------------
def _measurement(building: Building, frame: pd.DataFrame, i: int, **quality: Quality) -> Measurement:
    row = frame.iloc[i]
    servers = [float(row["p_server_1_kw"]), float(row["p_server_2_kw"])]
    return Measurement(step=i, time_utc=frame.index[i].to_pydatetime(),
                       theta_degc=[21.0] * building.n_zones, e_bat_kwh=50.0,
                       theta_air_degc=float(row["theta_air_degc"]), p_dem_kw=float(row["p_dem_kw"]),
                       p_server_kw=servers, p_pv_kw=float(row["p_pv_kw"]),
                       quality={n: PointQuality(quality=q) for n, q in quality.items()})


def test_persistence_is_tomorrow_equals_today(building):
    start = datetime(2023, 1, 10, tzinfo=UTC)
    frame = synthetic_frame(building, pd.Timestamp(start), pd.Timestamp(start + 96 * STEP), seed=1)
    provider = build_provider(ForecastSettings(forecast_source="persistence"), building)
    assert isinstance(provider, PersistenceForecast)
    with pytest.raises(Unavailable, match="no observations"):
        provider.forecast(start, 0, 48)
    for i in range(48):           # one day observed: steps 0..47
        provider.observe(_measurement(building, frame, i))
    fc = provider.forecast(start + 48 * STEP, 48, 72)
    # n < 48: the same time yesterday; n ≥ 48: two days back is beyond the data, so again the
    # same time of the observed day
    idx = [n % 48 for n in range(72)]
    np.testing.assert_allclose(fc.theta_air_degc, frame["theta_air_degc"].iloc[idx])
    np.testing.assert_allclose(fc.p_dem_kw, frame["p_dem_kw"].iloc[idx])
    np.testing.assert_allclose(np.asarray(fc.p_server_kw)[:, 0], frame["p_server_1_kw"].iloc[idx])
    np.testing.assert_allclose(fc.p_pv_kw, frame["p_pv_kw"].iloc[idx])
    np.testing.assert_allclose(fc.theta_air_past_degc, frame["theta_air_degc"].iloc[46:48])
    # a measurement whose boundary points are not good is not learnt from
    bad = _measurement(building, frame, 48, p_pv_kw=Quality.comm_fail)
    provider.observe(bad)
    assert provider.forecast(start + 49 * STEP, 49, 1).theta_air_past_degc[1] == \
        pytest.approx(frame["theta_air_degc"].iloc[47])   # step 48 is not there: latest held


def test_persistence_holds_the_latest_value_before_a_gap(building):
    start = datetime(2023, 1, 10, tzinfo=UTC)
    frame = synthetic_frame(building, pd.Timestamp(start), pd.Timestamp(start + 48 * STEP), seed=1)
    provider = PersistenceForecast(building)
    for i in range(40, 48):       # only the last four hours of the day observed
        provider.observe(_measurement(building, frame, i))
    fc = provider.forecast(start + 48 * STEP, 48, 48)
    np.testing.assert_allclose(fc.theta_air_degc[:40], frame["theta_air_degc"].iloc[40])
    np.testing.assert_allclose(fc.theta_air_degc[40:], frame["theta_air_degc"].iloc[40:48])
