"""The table contract of one synthetic year (DESIGN §4) and its physical plausibility."""

from __future__ import annotations

import datetime as dt
from zoneinfo import ZoneInfo

import numpy as np
import pandas as pd
import pytest

from shared.boundary import latent
from shared.boundary.build import column_units
from shared.boundary.calendar import calendar_features, year_index
from shared.boundary.load import ar1_continuous, g25_shape

TZ = "Europe/Berlin"   # the shipped building's site.timezone: the zone these tests know

BERLIN = ZoneInfo("Europe/Berlin")
STEP_H = 0.5


@pytest.fixture(scope="module")
def df(year_2023):
    return year_2023[0]


def test_index_and_columns_follow_the_contract(df, building):
    assert df.index.name == "time_utc"
    assert str(df.index.tz) == "UTC"
    assert len(df) == 17520
    assert df.index[0] == pd.Timestamp("2022-12-31 23:00", tz="UTC")
    assert df.index[-1] == pd.Timestamp("2023-12-31 22:30", tz="UTC")
    assert (np.diff(df.index.as_unit("s").asi8) == 1800).all()
    expected = ["theta_air_degc", "dir_hor_w_m2", "dif_hor_w_m2", "ghi_w_m2", "cloud_okta",
                "wind_m_s", "p_dem_kw", "p_server_1_kw", "p_server_2_kw", "p_pv_kw",
                "occupancy", "theta_ground_degc",
                *[f"irr_facade_{z.name}_w_m2" for z in building.zones],
                "tod_h", "dow", "is_holiday", "is_workday"]
    assert list(df.columns) == expected == list(column_units(building))
    assert df.drop(columns=["is_holiday", "is_workday"]).notna().all().all()
    assert df["dow"].dtype.kind == "i" and df["is_holiday"].dtype == bool


def test_leap_year_has_17568_rows():
    assert len(year_index(2024, TZ)) == 17568


def test_dst_days_have_46_and_50_half_hours(df):
    local_dates = pd.Series(df.index.tz_convert("Europe/Berlin").date)
    counts = local_dates.value_counts()
    assert counts[dt.date(2023, 3, 26)] == 46
    assert counts[dt.date(2023, 10, 29)] == 50
    assert counts[dt.date(2023, 6, 1)] == 48


def test_calendar_features_match_zoneinfo(df):
    # independent: the standard library's zoneinfo, row by row on a sample
    sample = df.iloc[::97]
    for ts, row in sample.iterrows():
        local = ts.to_pydatetime().astimezone(BERLIN)
        assert row.tod_h == local.hour + local.minute / 60
        assert row.dow == local.weekday()
    oct29 = df[df.index.tz_convert("Europe/Berlin").date == dt.date(2023, 10, 29)]
    # the repeated hour 02:00–03:00 shows up twice in local time of day
    assert (oct29.tod_h == 2.0).sum() == 2 and (oct29.tod_h == 2.5).sum() == 2


def test_hessian_holidays(df):
    local = df.index.tz_convert("Europe/Berlin")
    hol_dates = set(pd.Series(local.date)[df["is_holiday"].to_numpy()])
    # Hesse 2023: New Year, Good Friday, Easter Monday, 1 May, Ascension, Whit Monday,
    # Corpus Christi, German Unity, Christmas (25, 26)
    expected = {dt.date(2023, 1, 1), dt.date(2023, 4, 7), dt.date(2023, 4, 10),
                dt.date(2023, 5, 1), dt.date(2023, 5, 18), dt.date(2023, 5, 29),
                dt.date(2023, 6, 8), dt.date(2023, 10, 3), dt.date(2023, 12, 25),
                dt.date(2023, 12, 26)}
    assert hol_dates == expected
    assert not df.loc[df.is_holiday, "is_workday"].any()
    assert not df.loc[df.dow >= 5, "is_workday"].any()


def test_signs(df):
    assert (df.p_dem_kw <= 0).all()
    assert (df.p_server_1_kw <= 0).all() and (df.p_server_2_kw <= 0).all()
    assert (df.p_pv_kw >= 0).all()
    # the servers are part of the total
    assert (-df.p_dem_kw >= -(df.p_server_1_kw + df.p_server_2_kw)).all()
    assert df.occupancy.between(0, 1).all()


def test_mean_load_and_server_means(df, building):
    assert -df.p_dem_kw.mean() == pytest.approx(building.plant.mean_load_kw, rel=0.02)
    assert -df.p_server_1_kw.mean() == pytest.approx(30.0, rel=0.02)
    assert -df.p_server_2_kw.mean() == pytest.approx(22.0, rel=0.02)
    # the servers vary: weekly pattern, drift, noise — but stay near their mean
    s1 = -df.p_server_1_kw
    assert 0.01 < s1.std() / s1.mean() < 0.2


def test_load_follows_g25(df, building):
    """The non-server load correlates with demandlib's G25 shape (independent call)."""
    idx = df.index
    cal = calendar_features(idx, TZ)
    from shared.boundary.calendar import holiday_dates
    shape = g25_shape(idx, holiday_dates(range(2022, 2025)), "Europe/Berlin")
    rest = -(df.p_dem_kw - df.p_server_1_kw - df.p_server_2_kw)
    assert np.corrcoef(shape, rest)[0, 1] > 0.9
    weekday_mean = rest[cal.is_workday].mean()
    sunday_mean = rest[cal.dow == 6].mean()
    assert weekday_mean > 1.3 * sunday_mean


def test_ar1_matches_a_hand_loop_and_runs_on_over_new_year():
    phi, sigma = 0.9, 0.05
    # independent: the recursion written out, from the epoch year 2000
    x = np.random.default_rng([1, 3]).standard_normal() * sigma
    series = {}
    for y in (2000, 2001, 2002):
        e = np.random.default_rng([1, y, 3]).standard_normal(len(year_index(y, TZ)))
        out = np.empty(e.size)
        for k in range(e.size):
            x = phi * x + sigma * np.sqrt(1 - phi**2) * e[k]
            out[k] = x
        series[y] = out
    for y in (2001, 2002):
        np.testing.assert_allclose(ar1_continuous(y, 1, 3, phi, sigma), series[y], atol=1e-12)
    joined = np.concatenate(list(series.values()))
    assert joined.std() == pytest.approx(sigma, rel=0.1)
    assert np.corrcoef(joined[:-1], joined[1:])[0, 1] == pytest.approx(phi, abs=0.01)


def test_pv_yield_is_plausible(df, building):
    yield_kwh_per_kwp = df.p_pv_kw.sum() * STEP_H / building.plant.pv_peak_kwp
    assert 850 <= yield_kwh_per_kwp <= 1150
    assert df.p_pv_kw.max() <= building.plant.pv_peak_kwp


def test_pv_is_zero_at_night(df, building):
    import pvlib
    mid = df.index + pd.Timedelta(minutes=15)
    sp = pvlib.solarposition.get_solarposition(mid, building.site.latitude_deg,
                                               building.site.longitude_deg)
    elevation = sp["apparent_elevation"].to_numpy()
    night = elevation < -6.0
    assert (df.p_pv_kw.to_numpy()[night] == 0).all()
    assert (df.ghi_w_m2.to_numpy()[night] == 0).all()
    # twilight (sun 0–6° below the horizon) keeps a little diffuse light, nothing more
    twilight = (elevation >= -6.0) & (elevation < 0)
    assert df.p_pv_kw.to_numpy()[twilight].max() < 0.05 * building.plant.pv_peak_kwp


def test_ghi_is_direct_plus_diffuse(df):
    np.testing.assert_allclose(df.ghi_w_m2, df.dir_hor_w_m2 + df.dif_hor_w_m2, atol=1e-9)


def test_facades_see_the_sun_where_it_is(df, building):
    south = df["irr_facade_office_south_w_m2"]
    north = df["irr_facade_office_north_w_m2"]
    assert south.mean() > 1.8 * north.mean()
    local = df.index.tz_convert("Europe/Berlin")
    east, west = df["irr_facade_hall_a_w_m2"], df["irr_facade_hall_b_w_m2"]
    morning, evening = local.hour < 11, local.hour >= 15
    assert east[morning].mean() > 2 * west[morning].mean()
    assert west[evening].mean() > 2 * east[evening].mean()
    assert (df.filter(like="irr_facade_") >= 0).all().all()
    assert (df.filter(like="irr_facade_") < 1300).all().all()


def test_occupancy_low_on_weekends_holidays_and_nights(df):
    local = df.index.tz_convert("Europe/Berlin")
    day = (local.hour >= 9) & (local.hour < 16)
    assert df.occupancy[day & df.is_workday].mean() > 0.7
    assert df.occupancy[~df.is_workday].max() <= 0.05
    assert df.occupancy[(local.hour < 5) | (local.hour >= 21)].max() <= 0.05
    assert df.occupancy[df.is_holiday & (local.day_of_week < 5)].max() <= 0.05
    # day-to-day variation: the peaks of working days differ
    peaks = df.occupancy[df.is_workday].groupby(local[df.is_workday].date).max()
    assert peaks.std() > 0.03


def test_ground_temperature_is_kusuda_achenbach(df, building):
    """Hand calculation: damping exp(−z/D) and delay z/D with D = √(365.25 α / π)."""
    z, alpha = building.twin.ground_depth_m, building.twin.ground_diffusivity_m2_per_day
    d_damp = np.sqrt(365.25 * alpha / np.pi)
    doy = latent.day_of_year_fraction(df.index, "Europe/Berlin")
    from shared.boundary.weather import annual_harmonic
    m_a, amp_a, dmax_a = annual_harmonic(df.theta_air_degc.to_numpy(), doy)
    m_g, amp_g, dmax_g = annual_harmonic(df.theta_ground_degc.to_numpy(), doy)
    assert m_g == pytest.approx(m_a, abs=1e-6)
    assert amp_g == pytest.approx(amp_a * np.exp(-z / d_damp), rel=1e-6)
    lag_days = (z / d_damp) * 365.25 / (2 * np.pi)
    assert (dmax_g - dmax_a) % 365.25 == pytest.approx(lag_days, abs=1e-6)
    assert df.theta_ground_degc.std() < df.theta_air_degc.std()
