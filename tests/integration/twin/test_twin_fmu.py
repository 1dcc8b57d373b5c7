"""The C twin FMU through fmpy: validation, independent checks (DESIGN §3, issue 3 item 2)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from fmpy.validation import validate_fmu
from reference_twin import ReferenceTwin, StepInputs  # type: ignore[import-not-found]

from services.twin.boundary import boundary_row
from services.twin.engine import BoundaryRow, Command, Effects, EngineOptions
from services.twin.fmu_model import FmuTwinEngine, assemble_fmu
from services.twin.plant import actuate
from services.twin.synthetic import synthetic_frame
from shared.building import Building
from shared.model import discrete_model, q_other_kw

TS_S = 1800.0


def command_at(building: Building, k: int) -> Command:
    """A deterministic input pattern that also exceeds some limits (the FMU must clip)."""
    nb, n = len(building.building_idx), building.n_zones
    phase = np.arange(n)
    heat = 60.0 + 70.0 * np.sin(2 * np.pi * k / 48 + phase[:nb])  # negative → clipped to 0
    cool = -40.0 * (1 + np.cos(2 * np.pi * k / 48 + phase))       # up to −80, above some limits
    return Command(q_heat_kw=heat, q_cool_kw=cool, p_bat_kw=60.0 * np.sin(2 * np.pi * k / 96),
                   p_chp_kw=120.0 + 100.0 * np.cos(2 * np.pi * k / 48))


def test_fmu_passes_fmpy_validation(twin_fmu):
    assert validate_fmu(str(twin_fmu.fmu_path)) == []


def test_a_changed_description_needs_no_recompilation(building, tmp_path):
    """Three zones instead of nine: a new modelDescription for the same library."""
    data = building.model_dump()
    data["zones"] = [data["zones"][0], data["zones"][1], data["zones"][7]]
    data["couplings"] = [{"a": "office_north", "b": "office_south", "beta_kw_per_k": 1.5},
                         {"a": "office_south", "b": "server_1", "beta_kw_per_k": 0.3}]
    data["plant"]["server_loads_mean_kw"] = [30.0]
    data["initial_state"]["theta_degc"] = [20.0, 21.0, 18.0]
    small = Building.model_validate(data)
    fmu = assemble_fmu(small, tmp_path)
    assert validate_fmu(str(fmu.fmu_path)) == []
    eng = FmuTwinEngine(fmu, small, EngineOptions())
    try:
        frame = synthetic_frame(small, pd.Timestamp("2023-03-01", tz="UTC"),
                                pd.Timestamp("2023-03-02", tz="UTC"))
        for k in range(4):
            eng.step(boundary_row(frame, k, small),
                     Command(np.array([20.0, 20.0]), np.array([0.0, 0.0, -10.0]), 0.0, 0.0), TS_S)
        out = eng.outputs()
        assert out.theta_degc.shape == (3,)
        assert np.all(np.isfinite(out.theta_degc))
    finally:
        eng.close()


def test_gray_box_equivalence(building, twin_fmu):
    """All extra effects off: the FMU is the ZOH gray-box model of shared.model (item 2c)."""
    model = discrete_model(building)
    q_other = q_other_kw(building, building.ocp.theta_ground_mean_degc)
    eng = FmuTwinEngine(twin_fmu, building, EngineOptions(effects=Effects.gray_box()))
    frame = synthetic_frame(building, pd.Timestamp("2023-01-01", tz="UTC"),
                            pd.Timestamp("2023-01-15", tz="UTC"))
    x = np.asarray(building.initial_state.theta_degc, float)
    worst = 0.0
    try:
        for k in range(len(frame)):
            cmd = command_at(building, k)
            act = actuate(building, cmd)  # the gray-box model gets the delivered (clipped) inputs
            eng.step(boundary_row(frame, k, building), cmd, TS_S)
            u = np.concatenate([act.q_heat_kw, act.q_cool_kw])
            d = np.concatenate([[frame["theta_air_degc"].iloc[k]], q_other])
            x = model.A @ x + model.B @ u + model.S @ d
            out = eng.outputs()
            np.testing.assert_allclose(out.delivered.q_heat_kw, act.q_heat_kw, atol=1e-12)
            worst = max(worst, float(np.max(np.abs(out.theta_degc - x))))
    finally:
        eng.close()
    print(f"gray-box equivalence: max |Δθ| = {worst:.3e} K over {len(frame)} steps")
    assert worst < 1e-6


@pytest.mark.slow
def test_fmu_matches_scipy_reference_on_two_weeks_of_real_boundary_data(building, twin_fmu,
                                                                         dataset_dir):
    """Every effect on, two weeks of the data-set store's boundary data (item 2a): 1e-3 K."""
    from shared.boundary.store import dataset_name, load_span

    frame = load_span(dataset_name(7), pd.Timestamp("2023-01-09", tz="UTC"),
                      pd.Timestamp("2023-01-23", tz="UTC"), dataset_dir, building=building)
    assert len(frame) == 14 * 48
    ref = ReferenceTwin(building)
    eng = FmuTwinEngine(twin_fmu, building, EngineOptions(sensor_noise_sigma_k=0.0))
    worst = 0.0
    try:
        for k in range(len(frame)):
            row = boundary_row(frame, k, building)
            cmd = command_at(building, k)
            act = actuate(building, cmd)
            z = ref.step(StepInputs(row.theta_air_degc, row.theta_ground_degc, row.p_dem_kw,
                                    row.occupancy, row.p_server_kw, row.irr_facade_w_m2,
                                    act.q_heat_kw, act.q_cool_kw))
            eng.step(row, cmd, TS_S)
            out = eng.outputs()
            both = np.concatenate([out.theta_air_node_degc, out.theta_mass_degc])
            worst = max(worst, float(np.max(np.abs(both - z))))
    finally:
        eng.close()
    print(f"SciPy reference: max |Δθ| (air and mass nodes) = {worst:.3e} K over {len(frame)} steps")
    assert worst < 1e-3


def _constant_row(building: Building) -> BoundaryRow:
    return BoundaryRow(theta_air_degc=5.0, theta_ground_degc=9.0, p_dem_kw=-260.0, p_pv_kw=80.0,
                       occupancy=0.7, p_server_kw=-np.asarray(building.plant.server_loads_mean_kw),
                       irr_facade_w_m2=np.full(building.n_zones, 150.0))


def test_state_roundtrip_reproduces_the_trajectory(building, twin_fmu):
    opts = EngineOptions(seed=3, sensor_noise_sigma_k=0.05)
    a = FmuTwinEngine(twin_fmu, building, opts)
    b = FmuTwinEngine(twin_fmu, building, opts, instance_name="other")
    try:
        row = _constant_row(building)
        for k in range(5):
            a.step(row, command_at(building, k), TS_S)
        blob = a.get_state()
        b.set_state(blob)  # serialized state into another instance
        for k in range(5, 9):
            a.step(row, command_at(building, k), TS_S)
            b.step(row, command_at(building, k), TS_S)
            np.testing.assert_array_equal(a.outputs().theta_degc, b.outputs().theta_degc)
            assert a.outputs().e_bat_kwh == b.outputs().e_bat_kwh
    finally:
        a.close()
        b.close()


def test_noise_is_seeded_with_the_configured_sigma(building, twin_fmu):
    def run(seed: int) -> np.ndarray:
        eng = FmuTwinEngine(twin_fmu, building, EngineOptions(seed=seed, sensor_noise_sigma_k=0.2))
        try:
            diffs = []
            for k in range(200):
                eng.step(_constant_row(building), command_at(building, k), TS_S)
                o = eng.outputs()
                diffs.append(o.theta_degc - o.theta_air_node_degc)
            return np.array(diffs)
        finally:
            eng.close()

    d1, d2, d3 = run(1), run(1), run(2)
    np.testing.assert_array_equal(d1, d2)
    assert not np.array_equal(d1, d3)
    assert abs(d1.std() - 0.2) < 0.02  # 1800 draws: σ estimate within ±10 %
    assert abs(d1.mean()) < 0.02


def test_battery_efficiency_and_limits(building, twin_fmu):
    p = building.plant
    eng = FmuTwinEngine(twin_fmu, building, EngineOptions())
    try:
        row = _constant_row(building)
        zero_heat = np.zeros(len(building.building_idx))
        zero_cool = np.zeros(building.n_zones)
        e0 = eng.outputs().e_bat_kwh
        eng.step(row, Command(zero_heat, zero_cool, 20.0, 0.0), TS_S)
        assert eng.outputs().e_bat_kwh == pytest.approx(e0 + p.eta_bat_charge * 20.0 * 0.5, abs=1e-12)
        e1 = eng.outputs().e_bat_kwh
        eng.step(row, Command(zero_heat, zero_cool, -20.0, 0.0), TS_S)
        assert eng.outputs().e_bat_kwh == pytest.approx(e1 - 20.0 * 0.5 / p.eta_bat_discharge, abs=1e-12)
        for _ in range(10):  # charging at the limit: energy stops at e_bat_max, power is reduced
            eng.step(row, Command(zero_heat, zero_cool, p.p_bat_max_kw, 0.0), TS_S)
        out = eng.outputs()
        assert out.e_bat_kwh == pytest.approx(p.e_bat_max_kwh, abs=1e-9)
        assert out.delivered.p_bat_kw == pytest.approx(0.0, abs=1e-9)
        # grid balance of DESIGN §2.2 with the delivered values
        d = out.delivered
        balance = d.p_grid_kw - d.p_bat_kw + d.p_chp_kw + d.q_cool_kw.sum() / p.eer_cooling \
            + row.p_dem_kw + row.p_pv_kw
        assert balance == pytest.approx(0.0, abs=1e-9)
    finally:
        eng.close()


def test_internal_step_converges(building, twin_fmu):
    """60 s RK4 steps agree with 6 s steps (the integration error is far below the 1e-3 K bar)."""
    finer = building.model_copy(update={"twin": building.twin.model_copy(
        update={"max_internal_step_s": 6.0})})
    a = FmuTwinEngine(twin_fmu, building, EngineOptions())
    b = FmuTwinEngine(twin_fmu, finer, EngineOptions())
    try:
        for k in range(48):
            a.step(_constant_row(building), command_at(building, k), TS_S)
            b.step(_constant_row(building), command_at(building, k), TS_S)
        np.testing.assert_allclose(a.outputs().theta_mass_degc, b.outputs().theta_mass_degc, atol=1e-8)
        np.testing.assert_allclose(a.outputs().theta_air_node_degc, b.outputs().theta_air_node_degc,
                                   atol=1e-8)
    finally:
        a.close()
        b.close()


def test_fmpy_simulate_fmu_uses_the_descriptions_start_values(building, twin_fmu):
    """fmpy's generic master sets no parameters: the FMU must start from the XML start values."""
    from fmpy import simulate_fmu

    result = simulate_fmu(str(twin_fmu.fmu_path), stop_time=6 * 1800.0, output_interval=1800.0,
                          output=[f"theta_air_node_degc[{z}]" for z in building.zone_names])
    eng = FmuTwinEngine(twin_fmu, building, EngineOptions())
    zero = BoundaryRow(0.0, 0.0, 0.0, 0.0, 0.0, np.zeros(len(building.server_idx)),
                       np.zeros(building.n_zones))
    idle = Command(np.zeros(len(building.building_idx)), np.zeros(building.n_zones), 0.0, 0.0)
    try:
        for _ in range(6):
            eng.step(zero, idle, TS_S)
        last = np.array(list(result[-1])[1:])
        np.testing.assert_allclose(last, eng.outputs().theta_air_node_degc, atol=1e-12)
    finally:
        eng.close()


@pytest.mark.parametrize("q_dump_max_kw", [300.0, 100.0])
def test_chp_heat_beyond_the_demand_goes_to_the_cooler_as_the_plant_rules_say(
        building, tmp_path, q_dump_max_kw):
    """Issue 17 item 1: the FMU rejects CHP heat the zones do not take, up to the emergency
    cooler's capacity, and turns the CHP down beyond it — as services/twin/plant.py does."""
    b = building.model_copy(update={"plant": building.plant.model_copy(
        update={"q_dump_max_kw": q_dump_max_kw})})
    eng = FmuTwinEngine(assemble_fmu(b, tmp_path), b, EngineOptions())
    try:
        nb = len(b.building_idx)
        cmd = Command(np.full(nb, 5.0), np.zeros(b.n_zones), 0.0, 199.0)
        eng.step(_constant_row(b), cmd, TS_S)
        out = eng.outputs()
        want = actuate(b, cmd)
        q_chp = min(199.0 / 0.677, 5.0 * nb + q_dump_max_kw)   # by hand
        assert out.gains_kw["q_chp_kw"] == pytest.approx(q_chp, rel=1e-12)
        assert out.gains_kw["q_dump_kw"] == pytest.approx(q_chp - 5.0 * nb, rel=1e-12)
        assert out.delivered.p_chp_kw == pytest.approx(q_chp * 0.677, rel=1e-12)
        assert out.delivered.q_rad_kw == 0.0
        assert out.delivered.p_chp_kw == pytest.approx(want.p_chp_kw, rel=1e-12)
        assert out.gains_kw["q_dump_kw"] == pytest.approx(want.q_dump_kw, rel=1e-12)
    finally:
        eng.close()
