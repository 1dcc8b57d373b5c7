"""Weather resampling (DESIGN §4): the TRY file, the kNN chain, monthly climate."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from shared.boundary import weather
from shared.boundary.calendar import year_index
from shared.errors import InvalidInput

TZ = "Europe/Berlin"   # the shipped building's site.timezone: the zone these tests know

MONTHLY_TOLERANCE_K = 1.5


def test_reference_year_is_the_try_file():
    ref = weather.reference_year()
    assert len(ref) == 8760
    # first and last lines of TRY2010_12_Jahr.dat, read by eye
    first = ref.iloc[0]
    assert (first.MM, first.DD, first.HH) == (1, 1, 1)
    assert first.theta_air_degc == pytest.approx(6.5)
    assert first.wind_m_s == pytest.approx(4.5)
    assert (ref.iloc[-1].MM, ref.iloc[-1].DD, ref.iloc[-1].HH) == (12, 31, 24)
    assert ref.cloud_okta.between(0, 8).all()
    # the TRY's annual mean is the one the building description carries for the ground
    assert ref.theta_air_degc.mean() == pytest.approx(11.13, abs=0.01)


def test_knn_step_draws_a_successor_of_one_of_the_k_nearest():
    tm = weather._daily_mean_temperature()
    rng = np.random.default_rng(0)
    current, pos = 100, 102
    cand = (pos + np.arange(-10, 11)) % 365
    nearest = set(cand[np.argsort(np.abs(tm[cand] - tm[current]), kind="stable")[:5]])
    draws = {weather.knn_step(current, pos, rng, tm) for _ in range(300)}
    assert draws <= {(d + 1) % 365 for d in nearest}
    assert len(draws) >= 4  # all ranks get drawn, not only the nearest


def test_chain_stays_within_the_window_and_is_deterministic():
    days = weather.day_chain(2023, 7)
    dates = [dt.date(2022, 12, 31) + dt.timedelta(days=i) for i in range(len(days))]
    offset = np.array([(d - weather.reference_position(x) + 182) % 365 - 182
                       for d, x in zip(days, dates, strict=True)])
    assert np.abs(offset).max() <= 10
    np.testing.assert_array_equal(days, weather.day_chain(2023, 7))
    assert not np.array_equal(days, weather.day_chain(2023, 8))
    assert not np.array_equal(days[1:-1][:365], weather.day_chain(2022, 7)[1:-1][:365])


def test_years_join_without_a_jump():
    a, b = weather.day_chain(2022, 3), weather.day_chain(2023, 3)
    assert a[-2] == b[0]        # 31 Dec 2022 is the same reference day in both
    assert a[-1] == b[1]        # and so is 1 Jan 2023


def test_leap_years_have_366_days():
    assert len(weather.day_chain(2024, 1)) == 366 + 2


@pytest.mark.parametrize("year,seed", [(2021, 0), (2022, 1), (2023, 42), (2024, 7),
                                       (2025, 3)])
def test_monthly_means_stay_near_the_reference_year(year, seed):
    idx = year_index(year, TZ)
    w = weather.weather_30min(idx, year, seed)
    monthly = w.groupby(idx.tz_convert("Europe/Berlin").month)["theta_air_degc"].mean()
    ref = weather.reference_monthly_means_degc()
    np.testing.assert_allclose(monthly.to_numpy(), ref.to_numpy(), atol=MONTHLY_TOLERANCE_K)


def test_interpolation_hits_the_hourly_values():
    idx = year_index(2023, TZ)
    w = weather.weather_30min(idx, 2023, 5)
    hourly = weather.hourly_weather(2023, 5)
    common = idx.intersection(hourly.index)
    np.testing.assert_allclose(w.loc[common, "theta_air_degc"],
                               hourly.loc[common, "theta_air_degc"], atol=1e-12)
    # the half-hour between two hourly temperatures is their mean
    mid = idx[1]
    before, after = mid - np.timedelta64(30, "m"), mid + np.timedelta64(30, "m")
    expected = 0.5 * (hourly.loc[before, "theta_air_degc"] + hourly.loc[after, "theta_air_degc"])
    assert w.loc[mid, "theta_air_degc"] == pytest.approx(expected)


def test_annual_harmonic_recovers_a_sinusoid():
    d = np.arange(0, 365, 0.5)
    theta = 10.0 + 8.0 * np.cos(2 * np.pi / 365.25 * (d - 200.0))
    m, a, d_max = weather.annual_harmonic(theta, d)
    assert (m, a, d_max) == pytest.approx((10.0, 8.0, 200.0), abs=1e-9)


@pytest.mark.parametrize("year,seed", [(1999, 1), (2200, 1), (2023, -1)])
def test_bad_year_or_seed_is_invalid_input(year, seed):
    with pytest.raises(InvalidInput):
        weather.day_chain(year, seed)
