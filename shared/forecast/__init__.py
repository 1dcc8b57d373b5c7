"""Forecast providers (DESIGN §11): where a building gateway's ``GET forecast`` comes from.

One interface, three sources:

* :class:`~shared.forecast.dataset.DatasetForecast` — a boundary data set, perfect foresight
  (what the twin serves; ``EMS_FORECAST_SOURCE=dataset``);
* :class:`~shared.forecast.csv_file.FileForecast` — CSV files of weather and load forecasts a
  site's forecasting service drops (``file``; columns and units in that module), re-read
  whenever a file changes;
* :class:`~shared.forecast.persistence.PersistenceForecast` — tomorrow = today: each value is
  the one observed 24 h earlier (``persistence``; fed with the gateway's measurements).

``provider.forecast(start_utc, start_step, horizon)`` returns the
:class:`~shared.schemas.gateway.Forecast` for the steps starting at ``start_utc`` (step
``start_step``); ``provider.observe(measurement)`` hands it what the building measured (only
persistence uses it). :func:`build_provider` picks one from :class:`ForecastSettings`.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
import pandas as pd
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.building import Building
from shared.schemas.gateway import Forecast, Measurement

PAST_STEPS = 2
"""θ_air at k−2 and k−1 come with every forecast (the estimator's lagged features)."""


class ForecastProvider(Protocol):
    """Boundary forecasts for a building, from any source."""

    name: str

    def forecast(self, start_utc: datetime, start_step: int, horizon: int) -> Forecast:
        """Signals for the ``horizon`` steps from ``start_utc`` (a step boundary, UTC).

        Raises :class:`shared.errors.InvalidInput` for a bad request (horizon < 1, a time off
        the step grid) and :class:`shared.errors.Unavailable` when the source does not cover
        the window (yet).
        """
        ...

    def observe(self, measurement: Measurement) -> None:
        """What the building measured at a step (persistence learns from it; others ignore it)."""
        ...


class ForecastSettings(BaseSettings):
    """``EMS_FORECAST_*``: which provider a gateway uses."""

    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    forecast_source: Literal["dataset", "file", "persistence"] = Field(
        default="dataset", description="dataset: perfect forecasts from a boundary data set; "
                                       "file: CSV forecast files; persistence: tomorrow = today")
    forecast_dataset: str = Field(default="synthetic-seed42",
                                  description="the data set (source dataset) under data_dir")
    forecast_weather_file: Path | None = Field(
        default=None, description="source file: CSV with time_utc, theta_air_degc, p_pv_kw")
    forecast_load_file: Path | None = Field(
        default=None, description="source file: CSV with time_utc, p_dem_kw, p_server_<j>_kw "
                                  "(may be the weather file itself)")
    forecast_persistence_days: int = Field(
        default=7, ge=2, le=400, description="source persistence: observations kept [days]")
    data_dir: Path = Field(default=Path("var"), description="where data sets live")


def build_provider(settings: ForecastSettings, building: Building) -> ForecastProvider:
    """The provider ``settings`` name (files are checked here: a bad file fails at start-up)."""
    if settings.forecast_source == "dataset":
        from shared.forecast.dataset import DatasetForecast

        return DatasetForecast(settings.data_dir, settings.forecast_dataset, building)
    if settings.forecast_source == "file":
        from shared.errors import InvalidInput
        from shared.forecast.csv_file import FileForecast

        weather = settings.forecast_weather_file
        load = settings.forecast_load_file or weather
        if weather is None or load is None:
            raise InvalidInput("EMS_FORECAST_SOURCE=file needs EMS_FORECAST_WEATHER_FILE "
                               "(and EMS_FORECAST_LOAD_FILE unless the weather file has the "
                               "load columns too)", field="forecast_weather_file")
        return FileForecast(weather, load, building)
    from shared.forecast.persistence import PersistenceForecast

    return PersistenceForecast(building, keep_days=settings.forecast_persistence_days)


# --- helpers shared by the providers -----------------------------------------------------------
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


__all__ = ["PAST_STEPS", "ForecastProvider", "ForecastSettings", "assemble", "build_provider",
           "calendar", "past_times", "step_times"]
