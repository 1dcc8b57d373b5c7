"""Perfect forecasts from a boundary data set (DESIGN §4): what the twin serves, for a gateway."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd

from shared.building import Building
from shared.errors import InvalidInput, NotFound, Unavailable
from shared.features import server_feature_name
from shared.forecast.steps import PAST_STEPS, assemble, step_times
from shared.schemas.gateway import Forecast, Measurement


class SpanSource(Protocol):
    """Rows of a data set in [start, end) (``services.twin.boundary.BoundarySource``)."""

    def load_span(self, dataset: str, start_utc: pd.Timestamp,
                  end_utc: pd.Timestamp) -> pd.DataFrame: ...


class _Store:
    def __init__(self, data_dir: Path, building: Building) -> None:
        self.data_dir, self.building = Path(data_dir).resolve(), building

    def load_span(self, dataset: str, start_utc: pd.Timestamp,
                  end_utc: pd.Timestamp) -> pd.DataFrame:
        from shared.boundary.store import load_span

        return load_span(dataset, start_utc, end_utc, self.data_dir, building=self.building)


class DatasetForecast:
    """The data set's own values over the horizon (and θ_air at k−2, k−1 from it).

    Reads the data-set store under ``data_dir`` (a synthetic data set is built on first use,
    as for the twin), or ``source`` when given (tests, the twin's boundary sources).
    """

    def __init__(self, data_dir: Path, dataset: str, building: Building, *,
                 source: SpanSource | None = None) -> None:
        self.dataset = dataset
        self.building = building
        self.source = source or _Store(data_dir, building)
        self.name = f"dataset:{dataset}"

    def _span(self, start: pd.Timestamp, end: pd.Timestamp) -> pd.DataFrame:
        try:
            return self.source.load_span(self.dataset, start, end)
        except NotFound as exc:
            raise Unavailable(f"forecast data set {self.dataset!r}: {exc.detail}",
                              dataset=self.dataset) from exc
        except InvalidInput as exc:
            raise Unavailable(f"forecast data set {self.dataset!r} does not cover "
                              f"[{start}, {end}): {exc.detail}", dataset=self.dataset) from exc

    def forecast(self, start_utc: datetime, start_step: int, horizon: int) -> Forecast:
        times = step_times(self.building, start_utc, horizon)
        ts = times.freq
        end = times[-1] + ts
        try:
            df = self._span(times[0] - PAST_STEPS * ts, end)
            past = df["theta_air_degc"].to_numpy(float)[:PAST_STEPS]
            df = df.iloc[PAST_STEPS:]
        except Unavailable:   # the data set may begin at the window: repeat its first value
            df = self._span(times[0], end)
            past = np.repeat(float(df["theta_air_degc"].iloc[0]), PAST_STEPS)
        n_srv = len(self.building.server_idx)
        servers = np.column_stack([df[server_feature_name(j)].to_numpy(float)
                                   for j in range(n_srv)]) if n_srv else np.zeros((horizon, 0))
        return assemble(self.building, start_step, times, df["theta_air_degc"].to_numpy(float),
                        df["p_dem_kw"].to_numpy(float), servers, df["p_pv_kw"].to_numpy(float),
                        past)

    def observe(self, measurement: Measurement) -> None:
        """A perfect forecast learns nothing from measurements."""
