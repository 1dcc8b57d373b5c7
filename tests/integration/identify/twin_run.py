"""A short run of the twin FMU (DESIGN §3) for identification tests: its physics is richer than
the gray-box model's (air and mass nodes, seasonal ground, sun, occupants, plug and metered
server heat), so a fit to its data meets a model error, as with a real building.

The plant is driven in closed loop, as a run drives it: a proportional control of every zone to
its band plus seeded random excitation held over 2 h, so that the data say something about
every capacity and conductance.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from services.orchestrator.run.identify import zone_columns
from services.twin.boundary import boundary_row
from services.twin.engine import Command, EngineOptions
from services.twin.fmu_model import FmuTwinEngine, assemble_fmu
from services.twin.synthetic import synthetic_frame
from shared.building import Building, ZoneKind

START_UTC = pd.Timestamp("2023-01-30 00:00", tz="UTC")
GAIN_KW_PER_K = 20.0
"""Proportional gain of the driving control [kW/K]."""
SERVER_SET_DEGC = 18.0
EXCITATION_STEPS = 4


def twin_frame(building: Building, n_steps: int, seed: int, cache_dir: Path) -> pd.DataFrame:
    """An identification frame of ``n_steps`` steps of the twin from ``START_UTC``: row k holds
    the measured θ(k), θ_air(k) and the inputs the twin delivered over k → k+1."""
    rng = np.random.default_rng(seed)
    n, b_idx = building.n_zones, building.building_idx
    server = np.array([z.kind is ZoneKind.server for z in building.zones])
    set_degc = np.where(server, SERVER_SET_DEGC, building.ocp.theta_set_degc)
    qh_max = building.vector("q_heat_max_kw")[b_idx]
    qc_max = building.vector("q_cool_max_kw")
    boundary = synthetic_frame(building, START_UTC,
                               START_UTC + pd.Timedelta(seconds=building.ocp.ts_s * n_steps),
                               seed=seed)
    fmu = assemble_fmu(building, cache_dir)
    engine = FmuTwinEngine(fmu, building, EngineOptions(
        seed=seed, sensor_noise_sigma_k=building.twin.sensor_noise_sigma_k))
    theta = np.empty((n_steps, n))
    theta_air = boundary["theta_air_degc"].to_numpy(float)
    q_heat = np.empty((n_steps, len(b_idx)))
    q_cool = np.empty((n_steps, n))
    try:
        for k in range(n_steps):
            x = engine.outputs().theta_degc
            theta[k] = x
            if k % EXCITATION_STEPS == 0:
                r_heat = rng.uniform(-0.25, 0.25, len(b_idx)) * qh_max
                r_cool = rng.uniform(0.0, 0.3, n) * qc_max
            gap = set_degc - x
            heat = np.clip(GAIN_KW_PER_K * gap[b_idx] + r_heat + 0.3 * qh_max, 0.0, qh_max)
            cool = -np.clip(GAIN_KW_PER_K * np.maximum(-gap, 0.0) + r_cool * (gap < 1.0), 0.0,
                            qc_max)
            engine.step(boundary_row(boundary, k, building),
                        Command(q_heat_kw=heat, q_cool_kw=cool, p_bat_kw=0.0, p_chp_kw=0.0),
                        float(building.ocp.ts_s))
            delivered = engine.outputs().delivered
            assert delivered is not None
            q_heat[k], q_cool[k] = delivered.q_heat_kw, delivered.q_cool_kw
    finally:
        engine.close()
    frame = pd.DataFrame({"time_utc": boundary.index})
    frame[zone_columns("theta_degc", n)] = theta
    frame["theta_air_degc"] = theta_air
    frame[zone_columns("q_heat_kw", len(b_idx))] = q_heat
    frame[zone_columns("q_cool_kw", n)] = q_cool
    return frame
