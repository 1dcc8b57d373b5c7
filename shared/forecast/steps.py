"""What the forecast providers share: the step grid of a request, the calendar columns, the
assembly of a :class:`~shared.schemas.gateway.Forecast` (apart from :mod:`shared.forecast`,
which picks a provider and so imports them)."""

from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np
import pandas as pd

from shared.building import Building
from shared.schemas.gateway import Forecast

PAST_STEPS = 2
"""θ_air at k−2 and k−1 come with every forecast (the estimator's lagged features)."""


def step_times(building: Building, start_utc: datetime, horizon: int) -> pd.DatetimeIndex:
    """The UTC times of ``horizon`` steps from ``start_utc``; refuses a time off the grid."""
    from shared.errors import InvalidInput

    if horizon < 1:
        raise InvalidInput(f"horizon must be ≥ 1, got {horizon}", field="horizon")
    start = pd.Timestamp(start_utc)
    if start.tzinfo is None:
        raise InvalidInput("start_utc must be timezone-aware", field="start_utc")
    start = start.tz_convert("UTC")
    ts = pd.Timedelta(seconds=building.ocp.ts_s)
    if start != start.floor(ts):
        raise InvalidInput(f"{start.isoformat()} is not on a {building.ocp.ts_s} s step boundary",
                           field="start_utc")
    return pd.date_range(start, periods=horizon, freq=ts)


def calendar(building: Building, times: pd.DatetimeIndex) -> tuple[list[float], list[int]]:
    """Local time of day [h] and day of week (Monday = 0) in the building's timezone."""
    local = times.tz_convert(building.site.timezone)
    tod = (local.hour + local.minute / 60.0 + local.second / 3600.0).to_numpy(float)
    return tod.tolist(), [int(d) for d in local.day_of_week]


def assemble(building: Building, start_step: int, times: pd.DatetimeIndex,
             theta_air_degc: np.ndarray, p_dem_kw: np.ndarray, p_server_kw: np.ndarray,
             p_pv_kw: np.ndarray, theta_air_past_degc: np.ndarray) -> Forecast:
    """A :class:`Forecast` from columns over ``times`` (servers (T, n_server))."""
    tod, dow = calendar(building, times)
    return Forecast(
        start_step=start_step, time_utc=[t.to_pydatetime() for t in times],
        theta_air_degc=np.asarray(theta_air_degc, float).tolist(),
        p_dem_kw=np.asarray(p_dem_kw, float).tolist(),
        p_server_kw=np.asarray(p_server_kw, float).reshape(len(times), -1).tolist(),
        p_pv_kw=np.asarray(p_pv_kw, float).tolist(), tod_h=tod, dow=dow,
        theta_air_past_degc=np.asarray(theta_air_past_degc, float).tolist(),
    )


def past_times(building: Building, start_utc: datetime) -> pd.DatetimeIndex:
    """The times of steps k−2, k−1 before ``start_utc``."""
    ts = timedelta(seconds=building.ocp.ts_s)
    return pd.DatetimeIndex([pd.Timestamp(start_utc) - PAST_STEPS * ts + i * ts
                             for i in range(PAST_STEPS)]).tz_convert("UTC")
