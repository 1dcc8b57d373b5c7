"""Step records with a known remaining error, for report tests through the datastore."""

from __future__ import annotations

import numpy as np
import pandas as pd

from shared.building import Building
from shared.schemas.datastore import StepRecord

N_STEPS = 420
WARMUP = 336


def make_records(building: Building, *, seed: int, n_steps: int = N_STEPS,
                 warmup: int = WARMUP) -> list[StepRecord]:
    rng = np.random.default_rng(seed)
    n, n_b = building.n_zones, len(building.building_idx)
    start = pd.Timestamp("2023-01-31 12:00", tz="UTC") - pd.Timedelta(minutes=30 * warmup)
    theta = 22 + rng.normal(0, 0.3, (n_steps, n))
    r = rng.normal(0, 0.04, (n_steps, n))
    x_hat = np.vstack([theta[1:], theta[-1:]]) - r
    heat_max_kw = building.vector("q_heat_max_kw")[building.building_idx]   # the datastore's bounds
    recs = []
    for k in range(n_steps):
        t = start + pd.Timedelta(minutes=30 * k)
        recs.append(StepRecord(
            step=k, time_utc=t.to_pydatetime(), warmup=k < warmup, theta_degc=theta[k].tolist(),
            e_bat_kwh=50.0, theta_air_degc=3.0, p_dem_kw=-250.0, p_server_kw=[-30.0, -22.0],
            p_pv_kw=0.0, tod_h=(t.hour + t.minute / 60 + 1) % 24, dow=t.weekday(),
            q_heat_kw=(rng.uniform(0, 1, n_b) * heat_max_kw).tolist(), q_cool_kw=[0.0] * n, p_bat_kw=0.0,
            p_chp_kw=float(rng.uniform(0, 199)), p_grid_kw=float(rng.uniform(-100, 500)),
            x_hat_next_degc=x_hat[k].tolist(), eps_tilde_0=[0.0] * n,
        ))
    return recs
