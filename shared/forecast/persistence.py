"""Persistence forecasts: tomorrow = today (the classic baseline a forecast must beat).

The value for time t is the one observed at t − 24 h (t − 48 h, … when the horizon reaches
beyond the last observation). The provider learns from the measurements the gateway hands it
(``observe``): θ_air, P_dem, P_server and P_pv at the measurement's step time, each taken only
when its quality is good. Where the day before has no observation at that time (the first day,
a gap), the most recent observation before it is held; with no observation at all the forecast
is :class:`~shared.errors.Unavailable`. θ_air at k−2, k−1 are the observations there (else the
latest one). Observations older than ``keep_days`` are forgotten.
"""

from __future__ import annotations

import bisect
import threading
from datetime import datetime, timedelta

import numpy as np
import pandas as pd

from shared.building import Building
from shared.errors import InvalidInput, Unavailable
from shared.forecast.steps import PAST_STEPS, assemble, step_times
from shared.schemas.gateway import Forecast, Measurement, Quality

DAY = timedelta(days=1)


class PersistenceForecast:
    """Tomorrow = today, from observed boundary values."""

    name = "persistence"

    def __init__(self, building: Building, *, keep_days: int = 7) -> None:
        self.building = building
        self.keep = timedelta(days=keep_days)
        self.n_server = len(building.server_idx)
        self._times: list[datetime] = []            # sorted
        self._rows: dict[datetime, np.ndarray] = {}  # θ_air, P_dem, P_pv, P_server…
        self._lock = threading.Lock()

    def record(self, time_utc: datetime, theta_air_degc: float, p_dem_kw: float,
               p_server_kw: list[float] | np.ndarray, p_pv_kw: float) -> None:
        """One observed step (a later observation of the same time replaces it)."""
        servers = np.asarray(p_server_kw, float).reshape(-1)
        if servers.size != self.n_server:
            raise InvalidInput(f"{servers.size} server loads, the building has {self.n_server}")
        row = np.concatenate([[theta_air_degc, p_dem_kw, p_pv_kw], servers]).astype(float)
        if not np.isfinite(row).all():
            raise InvalidInput("an observation holds NaN or infinite values")
        t = pd.Timestamp(time_utc).tz_convert("UTC").to_pydatetime()
        with self._lock:
            if t not in self._rows:
                bisect.insort(self._times, t)
            self._rows[t] = row
            horizon = self._times[-1] - self.keep
            while self._times and self._times[0] < horizon:
                self._rows.pop(self._times.pop(0))

    def observe(self, measurement: Measurement) -> None:
        """Learn the boundary values of a measurement whose points are good."""
        names = ["theta_air_degc", "p_dem_kw", "p_pv_kw",
                 *(f"p_server_kw[{self.building.zone_names[i]}]" for i in self.building.server_idx)]
        if any(measurement.quality_of(n) is not Quality.good for n in names):
            return
        self.record(measurement.time_utc, measurement.theta_air_degc, measurement.p_dem_kw,
                    measurement.p_server_kw, measurement.p_pv_kw)

    def _value(self, t: datetime, last: datetime) -> np.ndarray:
        days = max(1, -(-(t - last) // DAY))   # ⌈(t − last)/24 h⌉, at least one day back
        src = t - days * DAY
        row = self._rows.get(src)
        if row is not None:
            return row
        i = bisect.bisect_right(self._times, src) - 1   # hold the latest before it
        return self._rows[self._times[max(i, 0)]]

    def forecast(self, start_utc: datetime, start_step: int, horizon: int) -> Forecast:
        times = step_times(self.building, start_utc, horizon)
        with self._lock:
            if not self._times:
                raise Unavailable("the persistence forecast has no observations yet")
            last = self._times[-1]
            rows = np.array([self._value(t.to_pydatetime(), last) for t in times])
            past = []
            for i in range(PAST_STEPS):
                t = (times[0] - (PAST_STEPS - i) * times.freq).to_pydatetime()
                row = self._rows.get(t)
                past.append(float((row if row is not None else self._rows[last])[0]))
        return assemble(self.building, start_step, times, rows[:, 0], rows[:, 1], rows[:, 3:],
                        rows[:, 2], np.array(past))
