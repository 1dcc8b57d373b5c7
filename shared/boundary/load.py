"""Electrical load: BDEW 2025 G25 commercial profile and two server loads (DESIGN §4).

Total load L(t) = L_rest(t) + Σ_j S_j(t) [kW], all ≥ 0, with mean exactly ``mean_total_kw``.
L_rest follows demandlib's ``G25`` (local time, Hessian holidays count as Sundays) times a
seeded AR(1) multiplicative noise; each server load S_j has a weekly pattern, a slow drift and
AR(1) noise around its mean. Table signs (§2.2, consumption negative):
``p_dem_kw = −L`` and ``p_server_j_kw = −S_j``.

The data-set options (``shared/boundary/options.py``) change L_rest and add a rack:
:func:`growth_factor`, :func:`second_shift_load_kw`, :func:`rack_load_kw`.

Note: demandlib's old ``ElecSlp`` fails with pandas ≥ 3.1; ``G25`` works.
"""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
from demandlib.bdew import G25
from scipy.signal import lfilter

from shared.boundary.weather import CHAIN_EPOCH_YEAR

LOAD_SOURCE = "BDEW 2025 standard load profile G25 (demandlib 0.2.2), holidays package (HE)"
LOAD_NOISE_PHI = 0.9          # AR(1) coefficient per half-hour [-]
LOAD_NOISE_SIGMA = 0.05       # stationary std of the multiplicative noise [-]
NOISE_FLOOR = 0.3             # the noise factor never goes below this [-]
SERVER_WEEKLY_AMPLITUDE = 0.08  # workday-daytime excess over nights/weekends [-]
SERVER_DRIFT_AMPLITUDE = 0.05   # slow drift, relative [-]
SERVER_DRIFT_PERIOD_DAYS = 120.0
SERVER_NOISE_PHI = 0.95
SERVER_NOISE_SIGMA = 0.03
WORK_START_H = 7.0
WORK_END_H = 18.0
DRIFT_EPOCH = pd.Timestamp("2000-01-01", tz="UTC")
STEPS_PER_DAY = 48
YEAR_DAYS = 365.25           # a year of load growth [d]


def ar1_continuous(year: int, seed: int, stream: int, phi: float, sigma: float) -> np.ndarray:
    """The AR(1) series of local ``year``, part of one series running from CHAIN_EPOCH_YEAR.

    Year y's innovations come from ``default_rng([seed, y, stream])``; the state carries over
    New Year, so consecutive years join like any two half-hours. Cost: one normal draw per
    half-hour since the epoch (~10 ms).
    """
    gain = sigma * np.sqrt(1.0 - phi**2)
    state = np.random.default_rng([seed, stream]).standard_normal() * sigma
    x = np.empty(0)
    for y in range(CHAIN_EPOCH_YEAR, year + 1):
        n = STEPS_PER_DAY * (dt.date(y + 1, 1, 1) - dt.date(y, 1, 1)).days  # DST shifts cancel
        e = np.random.default_rng([seed, y, stream]).standard_normal(n) * gain
        x, _ = lfilter([1.0], [1.0, -phi], e, zi=[phi * state])
        state = x[-1]
    return x


def g25_shape(index: pd.DatetimeIndex, holidays: set[dt.date], tz: str) -> np.ndarray:
    """Mean G25 power over each half-hour of the UTC ``index`` [kW per GWh/a]."""
    local = index.tz_convert(tz)
    start, end = local[0], local[-1] + pd.Timedelta(minutes=30)
    idx15 = pd.date_range(start, end, freq="15min", inclusive="left")
    profile = G25(idx15, holidays=sorted(holidays))
    values = np.asarray(profile, float).reshape(-1, 2).mean(axis=1)
    if values.size != index.size:
        raise RuntimeError("G25 profile does not match the time grid")
    return values


def server_load_kw(index: pd.DatetimeIndex, mean_kw: float, is_workday: np.ndarray,
                   tod_h: np.ndarray, year: int, seed: int, stream: int) -> np.ndarray:
    """One server load [kW, ≥ 0] with a weekly pattern, slow drift and noise; mean = mean_kw.

    The drift (a sine of random phase, period 120 d, counted from 2000-01-01) and the AR(1)
    noise run on across years, so a span over New Year has no jump.
    """
    daytime = is_workday & (tod_h >= WORK_START_H) & (tod_h < WORK_END_H)
    weekly = 1.0 + SERVER_WEEKLY_AMPLITUDE * (daytime - daytime.mean())
    days = np.asarray((index - DRIFT_EPOCH) / pd.Timedelta(days=1), float)
    phase = np.random.default_rng([seed, stream]).uniform(0, 2 * np.pi)
    drift = SERVER_DRIFT_AMPLITUDE * np.sin(2 * np.pi * days / SERVER_DRIFT_PERIOD_DAYS + phase)
    noise = ar1_continuous(year, seed, stream, SERVER_NOISE_PHI, SERVER_NOISE_SIGMA)
    s = np.clip(weekly + drift + noise, NOISE_FLOOR, None)
    return mean_kw * s / s.mean()


def total_load_kw(index: pd.DatetimeIndex, mean_total_kw: float, servers_kw: np.ndarray,
                  holidays: set[dt.date], tz: str, year: int, seed: int,
                  stream: int) -> np.ndarray:
    """Total load L = L_rest + Σ servers [kW, ≥ 0], mean(L) = ``mean_total_kw``.

    ``servers_kw`` is (T, n_server). L_rest is G25-shaped with AR(1) multiplicative noise,
    scaled so the total mean is exact.
    """
    servers_total = servers_kw.sum(axis=1)
    rest_mean = mean_total_kw - servers_total.mean()
    if rest_mean <= 0:
        raise ValueError("server loads exceed the mean total load")
    shape = g25_shape(index, holidays, tz)
    noise = np.clip(1.0 + ar1_continuous(year, seed, stream, LOAD_NOISE_PHI, LOAD_NOISE_SIGMA),
                    NOISE_FLOOR, None)
    rest = shape * noise
    rest = rest * rest_mean / rest.mean()
    return rest + servers_total


def growth_factor(index: pd.DatetimeIndex, pct_per_year: float, base_utc: pd.Timestamp) -> np.ndarray:
    """(1 + pct/100)^τ with τ = max(0, (t_mid − base) / 365.25 d) [-] (data-set option
    ``load_growth``); t_mid is the middle of each step, whose mean power the table holds."""
    mid = index + pd.Timedelta(minutes=15)
    years = np.maximum(np.asarray((mid - base_utc) / pd.Timedelta(days=YEAR_DAYS), float), 0.0)
    return (1.0 + pct_per_year / 100.0) ** years


def rack_load_kw(kw: float, year: int, seed: int, stream: int) -> np.ndarray:
    """An added server rack [kW, ≥ 0] over local ``year``: kw·max(1 + n, NOISE_FLOOR), n the
    servers' AR(1) noise on its own ``stream``, one series across years (data-set option
    ``server_rack``). A rack runs flat: no weekly pattern, no drift, no rescaling per year."""
    noise = ar1_continuous(year, seed, stream, SERVER_NOISE_PHI, SERVER_NOISE_SIGMA)
    return kw * np.clip(1.0 + noise, NOISE_FLOOR, None)


def second_shift_load_kw(rest_kw: np.ndarray, presence: np.ndarray, offset_steps: int) -> np.ndarray:
    """The non-server load with a second shift [kW] (data-set option ``shift_pattern``):
    max(L(t), P(t)·L(t − offset)), the first shift's load moved by ``offset_steps`` half-hours
    and weighed by the second shift's presence P [0, 1]."""
    if offset_steps < 1:
        raise ValueError("the second shift starts after the first")
    moved = np.zeros_like(rest_kw)
    moved[offset_steps:] = rest_kw[:-offset_steps]
    return np.where(presence > 0, np.maximum(rest_kw, presence * moved), rest_kw)
