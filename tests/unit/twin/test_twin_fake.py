"""The fake twin against the gray-box model (hand-built reference from shared.model)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.twin.engine import BoundaryRow, Command, Effects, EngineOptions
from services.twin.fake import FakeTwin
from services.twin.plant import actuate, delivered
from shared.building import load_building
from shared.model import discrete_model, q_other_kw
from shared.plant import grid_power_kw

B = load_building()
NB = len(B.building_idx)


def _row(theta_air: float = 3.0, servers=(-28.0, -25.0)) -> BoundaryRow:
    return BoundaryRow(theta_air, 9.0, -250.0, 50.0, 0.5, np.asarray(servers),
                       np.full(B.n_zones, 100.0))


def test_fake_with_extras_off_is_the_gray_box_model():
    fake = FakeTwin(B, EngineOptions(effects=Effects.gray_box()))
    model = discrete_model(B)
    d = np.concatenate([[3.0], q_other_kw(B, B.ocp.theta_ground_mean_degc)])
    x = np.asarray(B.initial_state.theta_degc, float)
    cmd = Command(np.full(NB, 40.0), np.r_[np.zeros(NB), -20.0, -15.0], 0.0, 0.0)
    for _ in range(20):
        fake.step(_row(), cmd, 1800.0)
        x = model.A @ x + model.B @ np.r_[cmd.q_heat_kw, cmd.q_cool_kw] + model.S @ d
    np.testing.assert_allclose(fake.outputs().theta_degc, x, atol=1e-12)


def test_fake_uses_the_metered_server_heat():
    a = FakeTwin(B, EngineOptions(effects=Effects(plug_heat=False)))
    b = FakeTwin(B, EngineOptions(effects=Effects(plug_heat=False)))
    cmd = Command(np.zeros(NB), np.zeros(B.n_zones), 0.0, 0.0)
    a.step(_row(servers=(-30.0, -22.0)), cmd, 1800.0)
    b.step(_row(servers=(-40.0, -22.0)), cmd, 1800.0)
    s1 = B.server_idx[0]
    # 10 kW more heat in server_1 over one step: the first column of B for that zone
    model = discrete_model(B)
    expected = model.S[:, 1 + s1] * 10.0
    np.testing.assert_allclose(b.outputs().theta_degc - a.outputs().theta_degc, expected, atol=1e-12)


def test_fake_snapshot_round_trip_with_noise():
    a = FakeTwin(B, EngineOptions(seed=4, sensor_noise_sigma_k=0.1))
    cmd = Command(np.full(NB, 10.0), np.zeros(B.n_zones), 5.0, 0.0)
    a.step(_row(), cmd, 1800.0)
    blob = a.get_state()
    a.step(_row(), cmd, 1800.0)
    expected = a.outputs().theta_degc
    b = FakeTwin(B, EngineOptions(seed=99, sensor_noise_sigma_k=0.1))
    b.set_state(blob)
    b.step(_row(), cmd, 1800.0)
    np.testing.assert_array_equal(b.outputs().theta_degc, expected)


heat = st.lists(st.floats(-50, 400), min_size=NB, max_size=NB)
cool = st.lists(st.floats(-200, 20), min_size=B.n_zones, max_size=B.n_zones)


@settings(max_examples=60, deadline=None)
@given(heat, cool, st.floats(-100, 100), st.floats(-50, 300), st.floats(-600, 0), st.floats(0, 750))
def test_delivered_values_respect_limits_and_the_balance(q_heat, q_cool, p_bat, p_chp, p_dem, p_pv):
    act = actuate(B, Command(np.asarray(q_heat), np.asarray(q_cool), p_bat, p_chp))
    hmax = B.vector("q_heat_max_kw")[B.building_idx]
    assert np.all(act.q_heat_kw >= 0) and np.all(act.q_heat_kw <= hmax + 1e-9)
    assert np.all(act.q_cool_kw <= 0) and np.all(act.q_cool_kw >= -B.vector("q_cool_max_kw") - 1e-9)
    assert 0 <= act.p_chp_kw <= B.plant.p_chp_max_kw
    assert 0 <= act.q_rad_kw <= B.plant.q_rad_max_kw + 1e-9
    assert act.q_rad_kw == pytest.approx(max(act.q_heat_kw.sum() - act.p_chp_kw / B.plant.c_cur, 0.0),
                                         abs=1e-9)
    dv = delivered(B, act, 7.0, p_dem, p_pv)
    # the same balance as the OCP's electrical side (shared.plant)
    assert dv.p_grid_kw == pytest.approx(
        float(grid_power_kw(B.plant, 7.0, act.p_chp_kw, act.q_cool_kw.sum(), p_dem, p_pv)), abs=1e-9)
