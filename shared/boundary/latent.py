"""Latent boundary signals the estimator never sees (DESIGN §3, §4).

* occupancy fraction [0, 1]: workdays have an arrival ramp, a lunch dip and a departure ramp,
  with the arrival and departure times and the peak level drawn per day from a seeded RNG;
  nights, weekends and Hessian holidays stay at a small background.
* a second shift (data-set option ``shift_pattern``): the same ramps around an evening start
  and end drawn per day; the occupancy is the larger of the two shifts'.
* ground temperature at depth z: Kusuda & Achenbach (1965),
  θ(z, t) = m − A·exp(−z/D)·cos(ω(t − t_min) − z/D), D = √(2α/ω), ω = 2π/365.25 d⁻¹,
  from the annual mean m, amplitude A and phase of the air temperature's first harmonic.
* façade irradiance: global irradiance on a vertical surface at the zone's façade azimuth.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

OCCUPANCY_BACKGROUND = 0.02     # cleaners, security [-]
ARRIVAL_MEAN_H, ARRIVAL_SD_H = 7.0, 0.3
DEPARTURE_MEAN_H, DEPARTURE_SD_H = 17.0, 0.4
RAMP_H = 1.0                    # arrival and departure ramps [h]
PEAK_LOW, PEAK_HIGH = 0.75, 1.0  # daily peak occupancy range [-]
LUNCH_START_H, LUNCH_END_H, LUNCH_DIP = 12.0, 13.0, 0.15
YEAR_DAYS = 365.25


def _ramp(x: np.ndarray) -> np.ndarray:
    return np.clip(x, 0.0, 1.0)


def occupancy_fraction(local_date_ordinal: np.ndarray, tod_mid_h: np.ndarray,
                       is_workday: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Occupancy fraction [0, 1] per row.

    ``local_date_ordinal`` identifies each row's local day (e.g. ``date.toordinal()``),
    ``tod_mid_h`` is the local time of day at the middle of the step [h].
    """
    present, peak = _daily_presence(local_date_ordinal, tod_mid_h, ARRIVAL_MEAN_H,
                                    DEPARTURE_MEAN_H, rng)
    lunch = (tod_mid_h >= LUNCH_START_H) & (tod_mid_h < LUNCH_END_H)
    level = peak * present * np.where(lunch, 1.0 - LUNCH_DIP, 1.0)
    occ = np.where(is_workday, np.maximum(level, OCCUPANCY_BACKGROUND), OCCUPANCY_BACKGROUND)
    return np.clip(occ, 0.0, 1.0)


def second_shift_presence(local_date_ordinal: np.ndarray, tod_mid_h: np.ndarray,
                          active: np.ndarray, start_h: float, end_h: float,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A second shift's presence P [0, 1] and its daily peak [-] per row (data-set option
    ``shift_pattern``), with :func:`occupancy_fraction`'s ramps.

    Start ~ N(start_h, ARRIVAL_SD_H) and end ~ N(end_h, DEPARTURE_SD_H) and the peak
    ~ U(PEAK_LOW, PEAK_HIGH) are drawn for every local day of the table, in this order, so
    the draws do not depend on which days are ``active`` (workdays from the option's month);
    P is 0 elsewhere.
    """
    present, peak = _daily_presence(local_date_ordinal, tod_mid_h, start_h, end_h, rng)
    return np.where(active, present, 0.0), peak


def _daily_presence(local_date_ordinal: np.ndarray, tod_mid_h: np.ndarray, start_mean_h: float,
                    end_mean_h: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Presence [0, 1] with 1-h ramps around a start ~ N(start_mean_h, ARRIVAL_SD_H) and an end
    ~ N(end_mean_h, DEPARTURE_SD_H), and a peak ~ U(PEAK_LOW, PEAK_HIGH), drawn per local day in
    this order, per row."""
    days, inverse = np.unique(local_date_ordinal, return_inverse=True)
    n = days.size
    start = rng.normal(start_mean_h, ARRIVAL_SD_H, n)[inverse]
    end = rng.normal(end_mean_h, DEPARTURE_SD_H, n)[inverse]
    peak = rng.uniform(PEAK_LOW, PEAK_HIGH, n)[inverse]
    present = (_ramp((tod_mid_h - start) / RAMP_H + 0.5)
               * _ramp((end - tod_mid_h) / RAMP_H + 0.5))
    return present, peak


def kusuda_ground_degc(day_of_year: np.ndarray, mean_degc: float, amplitude_k: float,
                       day_of_max: float, depth_m: float,
                       diffusivity_m2_per_day: float) -> np.ndarray:
    """Kusuda–Achenbach ground temperature [°C] at ``depth_m`` for fractional ``day_of_year``.

    The surface follows m + A·cos(ω(t − t_max)); at depth z the wave is damped by exp(−z/D)
    and delayed by z/D radians, D = √(365.25·α/π) [m].
    """
    omega = 2 * np.pi / YEAR_DAYS
    damping_depth_m = np.sqrt(2 * diffusivity_m2_per_day / omega)
    zd = depth_m / damping_depth_m
    return mean_degc + amplitude_k * np.exp(-zd) * np.cos(omega * (day_of_year - day_of_max) - zd)


def day_of_year_fraction(index: pd.DatetimeIndex, tz: str) -> np.ndarray:
    """Local day of year as a float (1 January 00:00 = 0) [d]."""
    local = index.tz_convert(tz)
    return (local.day_of_year - 1 + (local.hour + local.minute / 60.0) / 24.0).to_numpy(float)
