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

from datetime import datetime
from pathlib import Path
from typing import Literal, Protocol

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from shared.building import Building
from shared.forecast.steps import PAST_STEPS, assemble, calendar, past_times, step_times
from shared.schemas.gateway import Forecast, Measurement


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


__all__ = ["PAST_STEPS", "ForecastProvider", "ForecastSettings", "assemble", "build_provider",
           "calendar", "past_times", "step_times"]
