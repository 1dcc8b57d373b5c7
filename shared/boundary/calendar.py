"""The 30-minute UTC time grid of one local calendar year and its calendar features (DESIGN §4).

Timestamps are UTC; every calendar feature is computed in local time (the site's time zone,
``site.timezone`` of the building description: every caller passes it), so the local days of
the DST changes have 46 and 50 half-hours (in a zone with DST).
"""

from __future__ import annotations

import datetime as dt

import holidays as holidays_lib
import numpy as np
import pandas as pd

STEP = pd.Timedelta(minutes=30)
STEP_H = 0.5
INDEX_NAME = "time_utc"


def year_index(year: int, tz: str) -> pd.DatetimeIndex:
    """UTC half-hours from local ``year``-01-01 00:00 (inclusive) to ``year+1``-01-01 (exclusive)."""
    start = pd.Timestamp(year=year, month=1, day=1, tz=tz)
    end = pd.Timestamp(year=year + 1, month=1, day=1, tz=tz)
    idx = pd.date_range(start.tz_convert("UTC"), end.tz_convert("UTC"), freq=STEP,
                        inclusive="left", name=INDEX_NAME)
    return idx


def holiday_dates(years: list[int] | range, subdivision: str = "HE",
                  country: str = "DE") -> set[dt.date]:
    """Public holidays of ``country``/``subdivision`` (the ``holidays`` package) in ``years``."""
    cal = holidays_lib.country_holidays(country, subdiv=subdivision, years=list(years))
    return set(cal.keys())


def calendar_features(index: pd.DatetimeIndex, tz: str,
                      subdivision: str = "HE") -> pd.DataFrame:
    """``tod_h`` [h, local, 0..24), ``dow`` (local, Monday = 0), ``is_holiday``, ``is_workday``."""
    local = index.tz_convert(tz)
    tod_h = (local.hour + local.minute / 60.0).to_numpy(dtype=float)
    dow = local.day_of_week.to_numpy(dtype=np.int64)
    dates = local.date
    years = range(int(local.year.min()), int(local.year.max()) + 1)
    hol = holiday_dates(years, subdivision)
    is_holiday = np.fromiter((d in hol for d in dates), dtype=bool, count=len(dates))
    is_workday = (dow < 5) & ~is_holiday
    return pd.DataFrame({"tod_h": tod_h, "dow": dow, "is_holiday": is_holiday,
                         "is_workday": is_workday}, index=index)
