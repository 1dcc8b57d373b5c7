"""The virtual building's PLC program, plant stepping and served mapping (no network)."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pytest

from services.twin.fake import fake_engine_factory
from services.twin.field.config import accelerated
from services.twin.field.plant import Mode, Plc, VirtualPlant, local_thermostat
from services.twin.synthetic import SyntheticBoundarySource
from shared.building import Building, load_building
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import PointKind, Protocol, measurement_names
from shared.schemas.gateway import quality_names
from shared.schemas.points import points

START = datetime(2023, 2, 1, tzinfo=UTC)


@pytest.fixture(scope="module")
def building() -> Building:
    return load_building()


def test_quality_names_are_the_mapping_files_measurement_ids(building):
    required, delivered = measurement_names(building)
    assert quality_names(points(building)) == required + delivered


def test_local_thermostat_heats_cold_zones_and_cools_servers(building):
    theta = np.full(building.n_zones, 18.0)
    theta[building.server_idx] = 25.0
    out = local_thermostat(building, theta)
    ocp, names = building.ocp, building.zone_names
    for i in building.building_idx:
        z = building.zones[i]
        gain = 0.5 * z.c_th_kwh_per_k / ocp.ts_h
        assert out[f"q_heat_kw[{names[i]}]"] == pytest.approx(min(gain * 4.0, z.q_heat_max_kw))
        assert out[f"q_cool_kw[{names[i]}]"] == 0.0
    for i in building.server_idx:
        z = building.zones[i]
        gain = 0.5 * z.c_th_kwh_per_k / ocp.ts_h
        want = min(gain * (25.0 - ocp.server_band_degc[1]) + z.server_mean_kw, z.q_cool_max_kw)
        assert out[f"q_cool_kw[{names[i]}]"] == pytest.approx(-want)
    assert out["p_bat_kw"] == 0.0 and out["p_chp_kw"] == 0.0
    warm = local_thermostat(building, np.full(building.n_zones, 22.5))
    assert all(warm[f"q_heat_kw[{names[i]}]"] == 0.0 for i in building.building_idx)


def test_plc_needs_enable_and_a_changing_heartbeat():
    now = [100.0]
    plc = Plc(watchdog_s=3.0, clock=lambda: now[0])
    assert plc.mode() is Mode.local and plc.reason == "enable point cleared"
    plc.see(heartbeat=5, enable=1)
    assert plc.mode() is Mode.local          # one value is not a heartbeat yet
    now[0] += 1.0
    plc.see(heartbeat=6, enable=1)
    assert plc.mode() is Mode.ems
    now[0] += 2.9
    plc.see(heartbeat=6, enable=1)
    assert plc.mode() is Mode.ems            # within the watchdog
    now[0] += 0.2
    assert plc.mode() is Mode.local and "heartbeat stopped" in plc.reason
    plc.see(heartbeat=7, enable=1)
    assert plc.mode() is Mode.ems
    plc.see(heartbeat=8, enable=0)
    assert plc.mode() is Mode.local and plc.reason == "enable point cleared"


def test_plant_applies_clipped_setpoints_and_reports_mapping_values(building):
    plant = VirtualPlant(building, fake_engine_factory, SyntheticBoundarySource(building, seed=5),
                         dataset="synthetic", year=2023, start_utc=START, engine_kind="fake")
    v0 = plant.values()
    assert set(v0) | {"alive_counter"} == {p.id for p in load_example(Protocol.modbus_tcp,
                                                                       building).points
                                           if p.kind in (PointKind.measurement,
                                                         PointKind.alive_counter)}
    assert v0["delivered.p_grid_kw"] == 0.0
    names = building.zone_names
    first = names[building.building_idx[0]]
    m1 = plant.step({f"q_heat_kw[{first}]": 1e6, "p_chp_kw": 50.0, "p_bat_kw": float("nan")})
    assert m1.step == 1
    v1 = plant.values()
    assert v1[f"delivered.q_heat_kw[{first}]"] == building.zones[building.building_idx[0]].q_heat_max_kw
    assert v1["delivered.p_chp_kw"] == 50.0 and v1["delivered.p_bat_kw"] == 0.0
    assert v1[f"theta_degc[{names[0]}]"] == m1.theta_degc[0]
    plant.close()


def test_accelerated_mapping_moves_the_port_and_shrinks_wall_durations(building):
    base = load_example(Protocol.opcua, building)
    fast = accelerated(base, port=15000, speed=900.0)
    dev = fast.devices[0]
    assert (dev.port, dev.url) == (15000, "opc.tcp://127.0.0.1:15000/resems/")
    assert fast.control_cycle_s == pytest.approx(2.0)
    assert fast.lease_s(fast.of_kind(PointKind.setpoint)[0]) == pytest.approx(3.0)
    assert dev.scan_period_s == pytest.approx(0.2) and fast.heartbeat_period_s == pytest.approx(0.5)
    alive = fast.of_kind(PointKind.alive_counter)[0]
    assert alive.stale_after_s == pytest.approx(4.0)
    same = accelerated(base, port=None, speed=1.0)
    assert same == base
