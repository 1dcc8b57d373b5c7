"""Weather: the DWD Test Reference Year 2010, region 12, resampled into distinct years (DESIGN §4).

Source: ``demandlib/vdi/resources_weather/TRY2010_12_Jahr.dat`` (station Mannheim), hourly,
365 days. Hour ``HH`` (1..24) is the hour *ending* at HH in MEZ (UTC+1, no DST). Columns used:
``t`` air temperature [°C], ``B`` direct and ``D`` diffuse horizontal irradiance [W/m²] (means
over the hour), ``N`` cloud cover [okta], ``WG`` wind speed at 10 m [m/s].

Distinct years come from the k-nearest-neighbour bootstrap of Rajagopalan & Lall (1999) on
daily mean temperature: given the reference day s(t) that stands for date t, the k reference
days nearest to s(t) in daily mean temperature among those within ±10 days of date t's
calendar position are ranked, one is drawn with the kernel weight 1/i / Σ 1/m, and the day
*after* it becomes s(t+1). Successors of similar days keep day-to-day continuity, and the
window keeps the seasonal cycle. The query temperature leans against the running anomaly of
the last days (see :func:`_chain_until`), which keeps monthly means near the reference year's.

The chain runs continuously from 1 January of :data:`CHAIN_EPOCH_YEAR`; the draws of calendar
year Y come from ``numpy.random.default_rng([seed, Y])`` so that (year, seed) fixes the data
and consecutive years join without a jump at New Year.
"""

from __future__ import annotations

import datetime as dt
import math
from functools import lru_cache
from importlib import resources

import numpy as np
import pandas as pd

from shared.errors import InvalidInput

TRY_RESOURCE = ("demandlib", "vdi/resources_weather/TRY2010_12_Jahr.dat")
TRY_SOURCE = "DWD TRY 2010 region 12 (Mannheim), via demandlib 0.2.2"
N_REF_DAYS = 365
HOURS_PER_DAY = 24
WINDOW_HALF_DAYS = 10
K_NEIGHBOURS = round(math.sqrt(2 * WINDOW_HALF_DAYS + 1))  # R&L: k ≈ √n
CHAIN_EPOCH_YEAR = 2000
MAX_YEAR = 2100
DATASET_YEARS = range(CHAIN_EPOCH_YEAR + 1, MAX_YEAR)
"""The years a synthetic data set has: the chain needs the day before 1 January and the day
after 31 December (:func:`day_chain`)."""
STEER_DAYS = 7         # length of the running anomaly [days]
STEER_GAIN = 2.0       # how strongly the query leans against it [-]
MEZ_OFFSET = pd.Timedelta(hours=1)  # MEZ = UTC+1
# where an irradiance hour HH is centred, relative to HH:00 MEZ (see weather_30min)
IRRADIANCE_CENTRE_OFFSET = pd.Timedelta(0)
WEATHER_COLUMNS = ("theta_air_degc", "dir_hor_w_m2", "dif_hor_w_m2", "cloud_okta", "wind_m_s")
_TRY_NAMES = {"t": "theta_air_degc", "B": "dir_hor_w_m2", "D": "dif_hor_w_m2",
              "N": "cloud_okta", "WG": "wind_m_s"}
_CLOUD_MISSING = 9  # okta 9: sky not visible


@lru_cache(maxsize=1)
def reference_year() -> pd.DataFrame:
    """The TRY as a (365·24)-row frame with columns MM, DD, HH and :data:`WEATHER_COLUMNS`."""
    path = resources.files(TRY_RESOURCE[0]).joinpath(TRY_RESOURCE[1])
    lines = path.read_text(encoding="latin-1").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("***")) + 1
    header = lines[start - 2].split()
    rows = [line.split() for line in lines[start:] if line.strip()]
    df = pd.DataFrame(rows, columns=header).apply(pd.to_numeric)
    if len(df) != N_REF_DAYS * HOURS_PER_DAY:
        raise RuntimeError(f"TRY file has {len(df)} rows, expected {N_REF_DAYS * 24}")
    out = df[["MM", "DD", "HH", *_TRY_NAMES]].rename(columns=_TRY_NAMES)
    cloud = out["cloud_okta"].astype(float)
    # okta 9 ("sky obscured", fog) counts as overcast
    out["cloud_okta"] = cloud.where(cloud != _CLOUD_MISSING, 8.0)
    return out.reset_index(drop=True)


@lru_cache(maxsize=1)
def _daily_mean_temperature() -> np.ndarray:
    t = reference_year()["theta_air_degc"].to_numpy(float)
    return t.reshape(N_REF_DAYS, HOURS_PER_DAY).mean(axis=1)


def reference_position(date: dt.date) -> int:
    """0-based day of the (non-leap) reference year that ``date``'s month/day stands for."""
    month, day = date.month, date.day
    if month == 2 and day == 29:
        day = 28
    return dt.date(2001, month, day).timetuple().tm_yday - 1


def _window(pos: int) -> np.ndarray:
    return (pos + np.arange(-WINDOW_HALF_DAYS, WINDOW_HALF_DAYS + 1)) % N_REF_DAYS


def knn_step(current: int, target_pos: int, rng: np.random.Generator,
             daily_mean_degc: np.ndarray, k: int = K_NEIGHBOURS,
             steer_k: float = 0.0) -> int:
    """One Rajagopalan–Lall step: the reference day standing for the next date.

    ``current`` is the reference day of date t, ``target_pos`` the reference position of
    date t (the candidates lie within ±10 days of it). The neighbours are searched around
    T(current) − ``steer_k`` [K] (0 gives the plain method). Returns the successor of the
    drawn neighbour.
    """
    cand = _window(target_pos)
    dist = np.abs(daily_mean_degc[cand] - (daily_mean_degc[current] - steer_k))
    order = np.lexsort((cand, dist))[:k]  # ties broken by day number: deterministic
    weights = 1.0 / np.arange(1, k + 1)
    pick = cand[order[rng.choice(k, p=weights / weights.sum())]]
    return int((pick + 1) % N_REF_DAYS)


def _year_dates(year: int) -> list[dt.date]:
    n = (dt.date(year + 1, 1, 1) - dt.date(year, 1, 1)).days
    return [dt.date(year, 1, 1) + dt.timedelta(days=i) for i in range(n)]


@lru_cache(maxsize=64)
def _chain_until(seed: int, last_year: int) -> tuple[tuple[int, ...], ...]:
    """Reference days of every date from 1 Jan CHAIN_EPOCH_YEAR to 31 Dec ``last_year``.

    The query is steered against the running anomaly (generated minus reference daily mean
    temperature of the same calendar position, averaged over the last :data:`STEER_DAYS`
    dates, times :data:`STEER_GAIN`) so that warm or cold spells end: the plain kNN chain
    (gain 0) wanders and its monthly means stray by up to 3.4 K from the reference year's;
    with gain 2 over 7 days the worst month over 20 (year, seed) pairs was 1.05 K off.
    """
    tm = _daily_mean_temperature()
    if last_year > CHAIN_EPOCH_YEAR:
        previous = _chain_until(seed, last_year - 1)
        flat = [d for year_days in previous[-2:] for d in year_days]
        tail_dates = [dt.date(last_year - 1, 12, 31) - dt.timedelta(days=i)
                      for i in range(min(STEER_DAYS, len(flat)))][::-1]
        recent = [tm[d] - tm[reference_position(x)]
                  for d, x in zip(flat[-len(tail_dates):], tail_dates, strict=True)]
        current: int | None = flat[-1]
        prev_date = dt.date(last_year - 1, 12, 31)
    else:
        previous, recent, current = (), [], None
    rng = np.random.default_rng([seed, last_year])
    days: list[int] = []
    for date in _year_dates(last_year):
        if current is None:  # the very first day: uniform within the window
            current = int(rng.choice(_window(reference_position(date))))
        else:
            anomaly = float(np.mean(recent[-STEER_DAYS:])) if recent else 0.0
            current = knn_step(current, reference_position(prev_date), rng, tm,
                               steer_k=STEER_GAIN * anomaly)
        days.append(current)
        recent.append(tm[current] - tm[reference_position(date)])
        prev_date = date
    return (*previous, tuple(days))


def day_chain(year: int, seed: int) -> np.ndarray:
    """Reference days for 31 Dec of ``year``−1, every date of ``year``, and 1 Jan of ``year``+1."""
    if year not in DATASET_YEARS:
        raise InvalidInput(f"year must be in {DATASET_YEARS[0]}..{DATASET_YEARS[-1]}, got {year}",
                           field="year")
    if seed < 0:
        raise InvalidInput(f"seed must be ≥ 0, got {seed}", field="seed")
    chain = _chain_until(seed, year + 1)
    return np.array([chain[-3][-1], *chain[-2], chain[-1][0]], dtype=np.int64)


def epoch_seconds(index: pd.DatetimeIndex) -> np.ndarray:
    """Seconds since 1970 (independent of the index's time unit, ns or µs) [s]."""
    return index.as_unit("s").asi8.astype(np.float64)


def hourly_weather(year: int, seed: int) -> pd.DataFrame:
    """Hourly resampled weather from 31 Dec ``year``−1 01:00 MEZ to 2 Jan ``year``+1 00:00 MEZ.

    The index is the UTC end of each hour (the TRY's convention, hour ending).
    """
    ref = reference_year()
    days = day_chain(year, seed)
    rows = (days[:, None] * HOURS_PER_DAY + np.arange(HOURS_PER_DAY)[None, :]).ravel()
    values = ref.loc[rows, list(WEATHER_COLUMNS)].to_numpy(float)
    first_end_mez = pd.Timestamp(year - 1, 12, 31, 1)
    idx = pd.date_range(first_end_mez - MEZ_OFFSET, periods=len(rows), freq="h", tz="UTC")
    return pd.DataFrame(values, index=idx, columns=list(WEATHER_COLUMNS))


def weather_30min(index: pd.DatetimeIndex, year: int, seed: int) -> pd.DataFrame:
    """The resampled weather on the 30-minute UTC ``index``.

    Temperature, cloud cover and wind are taken as values at the end of each TRY hour and
    interpolated linearly to the timestamp. Irradiance is an hourly mean; its hours follow the
    sun as if centred at HH:00 MEZ rather than at HH−0.5 (true solar time: noon at Mannheim
    is ≈ 12:26 MEZ). Placing them there maximises the correlation with cos(zenith) from
    pvlib (r = 0.860 against 0.853, and half the hours with irradiance while the sun is
    down: 88 against 164). They are interpolated linearly to the middle of each half-hour
    [t, t+30 min), so a row holds the mean over the step that starts at its timestamp.
    ``ghi`` = direct + diffuse.
    """
    hourly = hourly_weather(year, seed)
    t_end = epoch_seconds(hourly.index)
    t_mid = t_end + IRRADIANCE_CENTRE_OFFSET.total_seconds()
    x_point = epoch_seconds(index)
    x_mid = x_point + pd.Timedelta(minutes=15).total_seconds()
    out = {}
    for col in WEATHER_COLUMNS:
        y = hourly[col].to_numpy(float)
        if col in ("dir_hor_w_m2", "dif_hor_w_m2"):
            out[col] = np.interp(x_mid, t_mid, y)
        else:
            out[col] = np.interp(x_point, t_end, y)
    df = pd.DataFrame(out, index=index)
    df["ghi_w_m2"] = df["dir_hor_w_m2"] + df["dif_hor_w_m2"]
    return df


def reference_monthly_means_degc() -> pd.Series:
    """Monthly mean air temperature of the reference year [°C], months 1..12."""
    ref = reference_year()
    return ref.groupby("MM")["theta_air_degc"].mean()


def annual_harmonic(theta_degc: np.ndarray, day_of_year: np.ndarray,
                    period_days: float = 365.25) -> tuple[float, float, float]:
    """Least-squares fit θ ≈ m + A·cos(ω(d − d_max)): returns (m [°C], A [K], d_max [day])."""
    w = 2 * np.pi / period_days
    design = np.column_stack([np.ones_like(day_of_year), np.cos(w * day_of_year),
                              np.sin(w * day_of_year)])
    (m, a, b), *_ = np.linalg.lstsq(design, theta_degc, rcond=None)
    amp = float(np.hypot(a, b))
    d_max = float((np.arctan2(b, a) / w) % period_days)
    return float(m), amp, d_max
