"""The design loads of services.orchestrator.building.design_loads hold the twin FMU at its set-points.

With the boundary held constant and every zone's heating or cooling fixed at the computed
steady-state load, the C twin (all effects on, no noise) must settle with every air node at its
design set-point: 22 °C in the building zones, 21 °C in the server rooms.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from services.orchestrator.building.design_loads import (
    gains_kw,
    heating_load_series_kw,
    setpoints_degc,
    steady_plant_heat_kw,
)
from services.twin.boundary import boundary_row
from services.twin.engine import Command, EngineOptions
from services.twin.fmu_model import FmuTwinEngine, assemble_fmu
from shared.boundary.build import column_units
from shared.building import Building

SETTLE_STEPS = 40 * 48
"""40 days of 30 min: many times the slowest zone time constant (~1 day)."""
TOLERANCE_K = 1e-3


@pytest.fixture(scope="module")
def unlimited(building: Building) -> Building:
    """The shipped building with limits that never clip (the test is about the loads)."""
    zones = [z.model_copy(update={"q_heat_max_kw": 0.0 if z.kind == "server" else 2000.0,
                                  "q_cool_max_kw": 2000.0}) for z in building.zones]
    plant = building.plant.model_copy(update={"q_rad_max_kw": 20000.0})
    return building.model_copy(update={"zones": zones, "plant": plant})


def _frame(building: Building, **values: float) -> pd.DataFrame:
    index = pd.date_range("2023-01-15", periods=1, freq="30min", tz="UTC", name="time_utc")
    frame = pd.DataFrame(0.0, index=index, columns=list(column_units(building)))
    for col, v in values.items():
        frame[col] = v
    return frame


def _settle(building: Building, frame: pd.DataFrame, q_kw: np.ndarray, tmp: Path) -> np.ndarray:
    fmu = assemble_fmu(building, tmp)
    theta_set = setpoints_degc(building)
    eng = FmuTwinEngine(fmu, building, EngineOptions(theta_start_degc=tuple(theta_set)))
    row = boundary_row(frame, 0, building)
    command = Command(q_heat_kw=np.maximum(q_kw, 0.0)[building.building_idx],
                      q_cool_kw=np.minimum(q_kw, 0.0), p_bat_kw=0.0, p_chp_kw=0.0)
    try:
        for _ in range(SETTLE_STEPS):
            eng.step(row, command, building.ocp.ts_s)
        out = eng.outputs()
        assert out.delivered is not None
        np.testing.assert_allclose(out.delivered.q_cool_kw, command.q_cool_kw)  # nothing clipped
        assert out.theta_air_node_degc is not None
        return out.theta_air_node_degc
    finally:
        eng.close()


def test_heating_design_load_holds_the_twin_at_its_setpoints(unlimited: Building,
                                                             tmp_path: Path) -> None:
    # the heating case: cold, nobody in, no plug loads (P_dem is the servers'), no sun
    frame = _frame(unlimited, theta_air_degc=-12.0, theta_ground_degc=7.0, occupancy=0.0,
                   p_dem_kw=-52.0, p_server_1_kw=-30.0, p_server_2_kw=-22.0)
    q = heating_load_series_kw(unlimited, frame)[0]
    # server rooms have no heating; in cold weather they still need their servers cooled
    cool = steady_plant_heat_kw(unlimited, frame["theta_air_degc"].to_numpy(),
                                frame["theta_ground_degc"].to_numpy(),
                                gains_kw(unlimited, frame))[0]
    q[unlimited.server_idx] = cool[unlimited.server_idx]
    theta = _settle(unlimited, frame, q, tmp_path)
    np.testing.assert_allclose(theta, setpoints_degc(unlimited), atol=TOLERANCE_K)


def test_cooling_design_load_holds_the_twin_at_its_setpoints(unlimited: Building,
                                                             tmp_path: Path) -> None:
    # the cooling case: hot, occupied, plug loads, sun on every façade, servers
    irr = {f"irr_facade_{z}_w_m2": 150.0 + 40.0 * i for i, z in enumerate(unlimited.zone_names)}
    frame = _frame(unlimited, theta_air_degc=32.0, theta_ground_degc=15.0, occupancy=0.85,
                   p_dem_kw=-380.0, p_server_1_kw=-33.0, p_server_2_kw=-24.0, **irr)
    q = steady_plant_heat_kw(unlimited, frame["theta_air_degc"].to_numpy(),
                             frame["theta_ground_degc"].to_numpy(), gains_kw(unlimited, frame))[0]
    assert (q < 0).all()      # every zone needs cooling on such a day
    theta = _settle(unlimited, frame, q, tmp_path)
    np.testing.assert_allclose(theta, setpoints_degc(unlimited), atol=TOLERANCE_K)
