"""shared.plant: one set of plant and cost equations for numpy and cvxpy alike (issue 19),
checked against hand calculations with the DESIGN §2.2/§2.3 numbers."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.building import load_building
from shared.plant import (
    battery_energy_next_kwh,
    boiler_heat_kw,
    chp_heat_kw,
    comfort_k2,
    energy_cost_eur,
    grid_balance_kw,
    grid_power_kw,
    heat_supply_kw,
    peak_cost_eur,
    server_k,
)

B = load_building()
P, PR = B.plant, B.prices


@settings(max_examples=50, deadline=None)
@given(
    p_bat=st.floats(-49, 49), p_chp=st.floats(0, 199), q_cool=st.floats(-660, 0),
    p_dem=st.floats(-600, 0), p_pv=st.floats(0, 750),
)
def test_the_grid_power_closes_the_balance(p_bat: float, p_chp: float, q_cool: float,
                                           p_dem: float, p_pv: float) -> None:
    p_grid = float(grid_power_kw(P, p_bat, p_chp, q_cool, p_dem, p_pv))
    # DESIGN §2.2 by hand: 0 = P_grid − P_bat + P_chp + Q_cool/1.78 + P_dem + P_pv
    assert p_grid - p_bat + p_chp + q_cool / 1.78 + p_dem + p_pv == pytest.approx(0, abs=1e-9)
    assert float(grid_balance_kw(P, p_grid, p_bat, p_chp, q_cool, p_dem, p_pv)) == \
        pytest.approx(0, abs=1e-9)


def test_couplings_by_hand() -> None:
    assert battery_energy_next_kwh(50.0, 20.0, 0.5) == pytest.approx(60.0)
    assert float(chp_heat_kw(P, 67.7)) == pytest.approx(100.0)          # c_cur = 0.677
    assert float(boiler_heat_kw(P, 250.0, 67.7)) == pytest.approx(150.0)
    assert float(heat_supply_kw(P, 150.0, 67.7)) == pytest.approx(250.0)


def test_costs_by_hand() -> None:
    # 100 kWh import, 10 kWh export, 92 kWh of boiler heat, 33 kWh of CHP electricity:
    # 0.25·100 − 0.07·10 + 0.08·(92/0.92 + 33/0.33) = 25 − 0.7 + 16 = 40.3 €
    assert float(energy_cost_eur(PR, P, import_kwh=100.0, export_kwh=10.0, q_rad_kwh=92.0,
                                 p_chp_kwh=33.0)) == pytest.approx(40.3)
    assert float(peak_cost_eur(PR, 2.0)) == pytest.approx(30.0)           # 15 €/kW
    dev = np.array([[1.0, -2.0], [0.5, 0.0]])
    w = np.array([0.25, 0.75])
    assert float(comfort_k2(w, dev)) == pytest.approx(0.25 * 1 + 0.75 * 4 + 0.25 * 0.25)
    assert float(server_k(w, np.array([[1.0, 0.0]]), np.array([[0.0, 2.0]]))) == \
        pytest.approx(0.25 + 1.5)


def test_the_same_functions_build_cvxpy_expressions() -> None:
    """Evaluated at given values, the cvxpy expressions equal the numpy results."""
    rng = np.random.default_rng(3)
    x = cp.Variable((4, 2))
    imp, exp, qrad, pchp = (cp.Variable(4) for _ in range(4))
    values = {x: rng.normal(size=(4, 2)), imp: rng.uniform(0, 300, 4),
              exp: rng.uniform(0, 50, 4), qrad: rng.uniform(0, 400, 4),
              pchp: rng.uniform(0, 199, 4)}
    for var, val in values.items():
        var.value = val
    w = np.array([0.4, 0.6])
    assert comfort_k2(w, x).is_convex()
    assert float(comfort_k2(w, x).value) == pytest.approx(float(comfort_k2(w, values[x])))
    cost = energy_cost_eur(PR, P, import_kwh=0.5 * cp.sum(imp), export_kwh=0.5 * cp.sum(exp),
                           q_rad_kwh=0.5 * cp.sum(qrad), p_chp_kwh=0.5 * cp.sum(pchp))
    ref = energy_cost_eur(PR, P, import_kwh=0.5 * values[imp].sum(),
                          export_kwh=0.5 * values[exp].sum(), q_rad_kwh=0.5 * values[qrad].sum(),
                          p_chp_kwh=0.5 * values[pchp].sum())
    assert cost.is_affine() and float(cost.value) == pytest.approx(float(ref), rel=1e-12)
    balance = grid_balance_kw(P, imp - exp, 0.0, pchp, -qrad, -300.0, 10.0)
    assert np.allclose(balance.value, grid_balance_kw(P, values[imp] - values[exp], 0.0,
                                                      values[pchp], -values[qrad], -300.0, 10.0))
