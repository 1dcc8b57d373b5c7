"""Synthetic residual data with a known ground truth (tests, benchmarks, regressor comparison).

Real residuals come from twin runs (DESIGN §5). Until they exist, this module makes
half-hourly feature series shaped like the boundary data (seasonal + daily ambient
temperature, an occupancy-driven electrical load, server loads around their means) and a
residual that is a *known* function of the features plus Gaussian noise, resembling what the
gray-box model misses in the twin:

* building zones: internal gains of people and plugs while occupied, solar gains through
  the windows with a façade-dependent peak time, and a lagged ambient term (the model's
  missing air-exchange dynamics), each as a temperature increment per step
  (gain [kW] × ts [h] / C [kWh/K]);
* server zones: a linear function of the server load deviation and the ambient temperature
  (so multiple linear regression can recover it exactly).

:func:`true_residual` evaluates the noise-free function on feature columns; tests check a
learned estimator against it, not against its own output.
"""

from __future__ import annotations

from datetime import datetime

import numpy as np
import pandas as pd

from services.estimator.training import eps_column
from shared.building import Building
from shared.features import feature_columns, server_feature_name

TS_S = 1800
STEPS_PER_DAY = 48
HOURS_PER_DAY = 24.0
DAYS_PER_YEAR = 365.25
PERSON_GAIN_KW = 0.1          # sensible heat per person [kW]
PLUG_GAIN_KW_PER_M2 = 0.004   # plug loads while occupied [kW/m²]
SOLAR_PEAK_KW_PER_M2 = 0.12   # transmitted solar gain at the daily peak [kW/m² window]
SOLAR_SEASON_AMPLITUDE = 0.5  # summer/winter modulation of the solar gain [-]
AMBIENT_MEAN_DEGC = 10.0
AMBIENT_SEASON_K = 8.0
AMBIENT_DAY_K = 4.0
AMBIENT_AR_SIGMA_K = 0.15
AMBIENT_AR_PHI = 0.995
LAG_GAIN_PER_K = 0.02         # ambient-lag term [K per K of θ_air(k) − θ_air(k−2)]
SERVER_LOAD_GAIN = 0.5        # share of the server load deviation the model misses [-]
SERVER_AMBIENT_KW_PER_K = 0.02
SERVER_AMBIENT_REF_DEGC = 15.0
DEFAULT_NOISE_K = 0.005


def occupancy(tod_h: np.ndarray, dow: np.ndarray) -> np.ndarray:
    """Share of people present [0, 1]: a smooth working day 07–18 h local, Monday–Friday."""
    day = np.clip(np.sin(np.pi * (tod_h - 7.0) / 11.0), 0.0, None)
    return np.where(np.asarray(dow) < 5, day, 0.0)


def solar_shape(tod_h: np.ndarray, theta_air_degc: np.ndarray, azimuth_deg: float) -> np.ndarray:
    """Relative solar gain [0, ~1.5]: peaks at 09 h (east) … 12 h (south) … 15 h (west);
    warmer ambient stands in for the sunnier season (the regressors see no irradiance)."""
    peak_h = 12.0 + (azimuth_deg - 180.0) / 30.0 if azimuth_deg else 12.0
    day = np.clip(np.cos(np.pi * (tod_h - peak_h) / 12.0), 0.0, None) ** 2
    season = 1.0 + SOLAR_SEASON_AMPLITUDE * np.tanh((theta_air_degc - AMBIENT_MEAN_DEGC) / 8.0)
    return day * season


def true_residual(building: Building, cols: dict[str, np.ndarray]) -> np.ndarray:
    """The noise-free residual ε(k) [K] per zone (rows × zones) from feature columns."""
    ts_h = TS_S / 3600.0
    tod, dow = np.asarray(cols["tod_h"], float), np.asarray(cols["dow"], float)
    theta = np.asarray(cols["theta_air_degc"], float)
    lag_term = theta - np.asarray(cols["theta_air_lag2_degc"], float)
    occ = occupancy(tod, dow)
    eps = np.zeros((tod.size, building.n_zones))
    for i in building.building_idx:
        z = building.zones[i]
        q_int_kw = z.floor_m2 * (z.persons_per_m2 * PERSON_GAIN_KW + PLUG_GAIN_KW_PER_M2) * occ
        q_sun_kw = z.windows_m2 * SOLAR_PEAK_KW_PER_M2 * solar_shape(tod, theta,
                                                                    z.facade_azimuth_deg)
        eps[:, i] = (q_int_kw + q_sun_kw) * ts_h / z.c_th_kwh_per_k + LAG_GAIN_PER_K * lag_term
    for j, i in enumerate(building.server_idx):
        z = building.zones[i]
        load_dev_kw = -np.asarray(cols[server_feature_name(j)], float) - z.server_mean_kw
        q_kw = SERVER_LOAD_GAIN * load_dev_kw + SERVER_AMBIENT_KW_PER_K * (
            theta - SERVER_AMBIENT_REF_DEGC)
        eps[:, i] = q_kw * ts_h / z.c_th_kwh_per_k
    return eps


def synthetic_features(building: Building, start_utc: datetime, n_steps: int,
                       seed: int) -> tuple[pd.DatetimeIndex, dict[str, np.ndarray]]:
    """Half-hourly feature columns from ``start_utc`` (local ToD/DoW in the site's zone)."""
    rng = np.random.default_rng(seed)
    # two steps before start_utc provide the θ_air lags of the first row
    t = pd.date_range(pd.Timestamp(start_utc).tz_convert("UTC") - pd.Timedelta(seconds=2 * TS_S),
                      periods=n_steps + 2, freq=f"{TS_S}s")
    local = t.tz_convert(building.site.timezone)
    tod = (local.hour + local.minute / 60.0).to_numpy(float)
    dow = local.day_of_week.to_numpy(float)
    doy = local.day_of_year.to_numpy(float)
    ar = np.zeros(t.size)
    shocks = rng.normal(0.0, AMBIENT_AR_SIGMA_K, t.size)
    for k in range(1, t.size):
        ar[k] = AMBIENT_AR_PHI * ar[k - 1] + shocks[k]
    theta = (AMBIENT_MEAN_DEGC + AMBIENT_SEASON_K * np.sin(2 * np.pi * (doy - 110) / DAYS_PER_YEAR)
             + AMBIENT_DAY_K * np.sin(2 * np.pi * (tod - 9.0) / HOURS_PER_DAY) + ar)
    occ = occupancy(tod, dow)
    mean_kw = building.plant.mean_load_kw
    p_dem = -(mean_kw * (0.6 + 0.8 * occ) * (1 + 0.05 * rng.standard_normal(t.size)))
    servers = np.column_stack([
        -(m * (1 + 0.1 * np.sin(2 * np.pi * tod / HOURS_PER_DAY + j)
               + 0.05 * rng.standard_normal(t.size)))
        for j, m in enumerate(building.plant.server_loads_mean_kw)])
    cols = feature_columns(theta[2:], p_dem[2:], servers[2:], tod[2:], dow[2:], theta[:2])
    return t[2:], cols


def synthetic_run(building: Building, start_utc: datetime, n_steps: int, *, seed: int,
                  noise_k: float = DEFAULT_NOISE_K) -> pd.DataFrame:
    """A run's training rows: ``step, time_utc``, the features and ``eps_<i>`` (1-based)."""
    times, cols = synthetic_features(building, start_utc, n_steps, seed)
    eps = true_residual(building, cols)
    eps = eps + np.random.default_rng(seed + 1).normal(0.0, noise_k, eps.shape)
    df = pd.DataFrame({"step": np.arange(n_steps), "time_utc": times, **cols})
    for i in range(building.n_zones):
        df[eps_column(i)] = eps[:, i]
    return df


# ----------------------------------------------------------------- from a boundary data set

WINDOW_G_VALUE = 0.35       # transmitted share of facade irradiance [-]
PLUG_SHARE_UNMODELLED = 0.05  # share of the building load that ends up as unmodelled heat [-]


def boundary_residual(building: Building, boundary: pd.DataFrame) -> np.ndarray:
    """A twin-like residual [K] (rows × zones) from a boundary data set (DESIGN §4 columns).

    Drivers the regressors do *not* see directly: the occupancy signal (people), facade
    irradiance per zone (sun through the windows), and the unmodelled share of the plug load,
    spread over the building zones by floor area. Server zones: as :func:`true_residual`.
    """
    ts_h = TS_S / 3600.0
    occ = boundary["occupancy"].to_numpy(float)
    p_dem = boundary["p_dem_kw"].to_numpy(float)
    servers = sum(boundary[server_feature_name(j)].to_numpy(float)
                  for j in range(len(building.server_idx)))
    plug_kw = PLUG_SHARE_UNMODELLED * np.clip(-(p_dem - servers), 0.0, None)
    floor = np.array([building.zones[i].floor_m2 for i in building.building_idx], float)
    theta = boundary["theta_air_degc"].to_numpy(float)
    lag_term = theta - np.concatenate([theta[:2], theta[:-2]])
    eps = np.zeros((len(boundary), building.n_zones))
    for n, i in enumerate(building.building_idx):
        z = building.zones[i]
        irr = boundary[f"irr_facade_{z.name}_w_m2"].to_numpy(float) / 1000.0  # [kW/m²]
        q_kw = (z.floor_m2 * z.persons_per_m2 * PERSON_GAIN_KW * occ
                + plug_kw * floor[n] / floor.sum() + WINDOW_G_VALUE * z.windows_m2 * irr)
        eps[:, i] = q_kw * ts_h / z.c_th_kwh_per_k + LAG_GAIN_PER_K * lag_term
    cols = {"theta_air_degc": theta, **{server_feature_name(j): boundary[server_feature_name(j)]
                                        .to_numpy(float) for j in range(len(building.server_idx))}}
    for j, i in enumerate(building.server_idx):
        z = building.zones[i]
        load_dev_kw = -cols[server_feature_name(j)] - z.server_mean_kw
        q_kw = SERVER_LOAD_GAIN * load_dev_kw + SERVER_AMBIENT_KW_PER_K * (
            theta - SERVER_AMBIENT_REF_DEGC)
        eps[:, i] = q_kw * ts_h / z.c_th_kwh_per_k
    return eps


def boundary_run(building: Building, boundary: pd.DataFrame, *, seed: int,
                 noise_k: float = DEFAULT_NOISE_K) -> pd.DataFrame:
    """Training rows from a boundary data set (index ``time_utc``): the features the
    controller would record (``shared.features.feature_columns``) and a twin-like residual
    plus Gaussian noise. The first two rows only provide the θ_air lags."""
    theta = boundary["theta_air_degc"].to_numpy(float)
    servers = np.column_stack([boundary[server_feature_name(j)].to_numpy(float)
                               for j in range(len(building.server_idx))])
    cols = feature_columns(theta[2:], boundary["p_dem_kw"].to_numpy(float)[2:], servers[2:],
                           boundary["tod_h"].to_numpy(float)[2:],
                           boundary["dow"].to_numpy(float)[2:], theta[:2])
    eps = boundary_residual(building, boundary)[2:]
    eps = eps + np.random.default_rng(seed).normal(0.0, noise_k, eps.shape)
    times = pd.DatetimeIndex(boundary.index[2:]).tz_convert("UTC")
    df = pd.DataFrame({"step": np.arange(times.size), "time_utc": times, **cols})
    for i in range(building.n_zones):
        df[eps_column(i)] = eps[:, i]
    return df
