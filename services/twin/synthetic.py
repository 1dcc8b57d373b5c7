"""A small, fast synthetic boundary source with the data-set contract (tests, demos).

Smooth daily and seasonal cycles plus seeded noise; not the DESIGN §4 generator (that is
``shared.boundary``), just enough structure to exercise the twin in a few milliseconds.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from services.twin.boundary import facade_column
from shared.building import Building
from shared.features import server_feature_name

STEP = pd.Timedelta(minutes=30)


def synthetic_frame(building: Building, start_utc: pd.Timestamp, end_utc: pd.Timestamp,
                    seed: int = 0) -> pd.DataFrame:
    """Rows in [start_utc, end_utc); the values at a timestamp do not depend on the span."""
    index = pd.date_range(pd.Timestamp(start_utc).tz_convert("UTC"),
                          pd.Timestamp(end_utc).tz_convert("UTC"), freq=STEP,
                          inclusive="left", name="time_utc")
    t_h = (index - pd.Timestamp("2000-01-01", tz="UTC")).total_seconds().to_numpy() / 3600.0
    step_no = np.round(t_h * 2).astype(np.int64)
    local = index.tz_convert(building.site.timezone)
    tod = (local.hour + local.minute / 60.0).to_numpy(float)
    dow = local.day_of_week.to_numpy()
    doy = local.day_of_year.to_numpy(float)
    workday = dow < 5
    # noise from a hash of the step number, so any span gives the same value at a timestamp
    rng_u = np.array([np.random.default_rng([seed, int(s) % (2**32)]).standard_normal(2)
                      for s in step_no]) if index.size else np.zeros((0, 2))
    season = -np.cos(2 * np.pi * (doy - 20) / 365.0)
    day = np.sin(2 * np.pi * (tod - 9) / 24.0)
    theta_air = 10.0 + 9.0 * season + 4.0 * day + 0.5 * rng_u[:, 0]
    sun_up = np.clip(np.sin(np.pi * (tod - 6) / 12.0), 0, None) * (tod > 6) * (tod < 18)
    ghi = (350 + 250 * season) * sun_up
    occupancy = np.where(workday & (tod >= 7) & (tod < 18), 0.9, 0.03)
    p_server = np.column_stack([
        -(building.zones[i].server_mean_kw * (1.0 + 0.05 * day) + 0.5 * rng_u[:, 1])
        for i in building.server_idx]) if len(building.server_idx) else np.zeros((index.size, 0))
    load = building.plant.mean_load_kw * (0.8 + 0.4 * occupancy) + 5 * rng_u[:, 1]
    frame = pd.DataFrame(index=index)
    frame["theta_air_degc"] = theta_air
    frame["dir_hor_w_m2"] = 0.6 * ghi
    frame["dif_hor_w_m2"] = 0.4 * ghi
    frame["ghi_w_m2"] = ghi
    frame["cloud_okta"] = 4.0
    frame["wind_m_s"] = 3.0
    frame["p_dem_kw"] = -np.maximum(load, -p_server.sum(axis=1))
    for j in range(p_server.shape[1]):
        frame[server_feature_name(j)] = p_server[:, j]
    frame["p_pv_kw"] = building.plant.pv_peak_kwp * ghi / 1000.0 * 0.8
    frame["occupancy"] = occupancy
    frame["theta_ground_degc"] = building.ocp.theta_ground_mean_degc + 4.0 * season
    for z in building.zones:
        facing_south = np.cos(np.deg2rad(z.facade_azimuth_deg - 180.0))
        frame[facade_column(z.name)] = ghi * (0.35 + 0.3 * facing_south)
    frame["tod_h"] = tod
    frame["dow"] = dow
    frame["is_holiday"] = False
    frame["is_workday"] = workday
    return frame


class SyntheticBoundarySource:
    """Any data-set name gives the synthetic frame (seeded by the source's seed)."""

    def __init__(self, building: Building, seed: int = 0,
                 end_utc: pd.Timestamp | None = None) -> None:
        self.building = building
        self.seed = seed
        self.end_utc = end_utc  # optional end of the data, to test running off its end

    def load_span(self, dataset: str, start_utc: pd.Timestamp, end_utc: pd.Timestamp) -> pd.DataFrame:
        from shared.errors import InvalidInput

        if self.end_utc is not None and pd.Timestamp(end_utc) > self.end_utc:
            raise InvalidInput(f"data set {dataset!r} ends at {self.end_utc}")
        return synthetic_frame(self.building, start_utc, end_utc, self.seed)
