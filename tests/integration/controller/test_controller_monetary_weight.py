"""A run's weight of J_mon (issue 17 item 4, the comfort-only variant): one compiled problem.

* the building's own weight, given explicitly, solves exactly the problem it solved before;
* with weight 0 the plan and every non-monetary cost term do not depend on the prices;
* weight 0 equals an independently built problem whose building description says 0.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.controller.ocp import OcpInputs, OcpProblem
from shared.building import Building, Prices

HORIZON = 12
PLAN_FIELDS = ("q_heat_kw", "q_cool_kw", "p_bat_kw", "p_chp_kw", "q_rad_kw", "p_import_kw",
               "p_export_kw", "theta_degc", "e_bat_kwh")
DEAR = Prices(c_gas_eur_per_kwh=0.2, c_buy_eur_per_kwh=0.6, c_sell_eur_per_kwh=0.01,
              c_peak_eur_per_kw=40.0)


@pytest.fixture(scope="module")
def ocp(building: Building) -> OcpProblem:
    return OcpProblem(building, horizon_steps=HORIZON)


def _inputs(building: Building, seed: int) -> OcpInputs:
    rng = np.random.default_rng(seed)
    k = np.arange(HORIZON) + rng.integers(0, 48)
    day = np.sin(2 * np.pi * (k - 12) / 48)
    return OcpInputs(
        theta_degc=rng.uniform(19, 24, building.n_zones), e_bat_kwh=float(rng.uniform(12, 86)),
        theta_air_degc=rng.uniform(-5, 15) + 5 * day,
        p_dem_kw=-250 - 60 * np.maximum(day, 0) - rng.uniform(0, 30, HORIZON),
        p_pv_kw=np.maximum(0, rng.uniform(100, 600) * day),
        eps_tilde_k=rng.normal(0, 0.05, (HORIZON, building.n_zones)),
        month_peak_kw=float(rng.uniform(0, 300)))


def _plan(result) -> dict[str, np.ndarray]:
    assert result.ok, result.status
    return {f: np.asarray(getattr(result.plan, f)).copy() for f in PLAN_FIELDS}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_buildings_weight_gives_exactly_the_solution_as_before(ocp, building, seed) -> None:
    base = _inputs(building, seed)
    before = ocp.solve(base)
    plan_before, terms_before = _plan(before), dict(before.cost_terms)
    explicit = ocp.solve(replace(base, weight_monetary=building.ocp.weight_monetary))
    for f, v in _plan(explicit).items():
        np.testing.assert_array_equal(v, plan_before[f], err_msg=f)
    assert explicit.cost_terms == terms_before


@pytest.mark.parametrize("seed", [0, 3])
def test_with_weight_zero_prices_change_nothing_but_the_euros(ocp, building, seed) -> None:
    base = replace(_inputs(building, seed), weight_monetary=0.0)
    cheap, dear = ocp.solve(base), ocp.solve(replace(base, prices=DEAR))
    plan_cheap = _plan(cheap)
    for f, v in _plan(dear).items():
        np.testing.assert_array_equal(v, plan_cheap[f], err_msg=f)
    for key in ("comfort_k2", "server_k", "regularization", "comfort_weighted",
                "server_weighted", "monetary_weighted", "objective"):
        assert dear.cost_terms[key] == cheap.cost_terms[key], key
    assert cheap.cost_terms["monetary_weighted"] == 0.0
    # the € are priced at the real prices: they do change
    assert dear.cost_terms["monetary_eur"] > 1.5 * cheap.cost_terms["monetary_eur"]
    # and comfort only does track better than the default trade-off
    default = ocp.solve(replace(base, weight_monetary=None))
    assert cheap.cost_terms["comfort_k2"] < default.cost_terms["comfort_k2"]


def test_weight_zero_equals_a_building_described_with_weight_zero(ocp, building) -> None:
    data = building.model_dump()
    data["ocp"]["weight_monetary"] = 0.0
    reference = OcpProblem(Building.model_validate(data), horizon_steps=HORIZON,
                           direct_piqp=False)
    for seed in (4, 5):
        base = _inputs(building, seed)
        ours = ocp.solve(replace(base, weight_monetary=0.0))
        ref = reference.solve(base, "CLARABEL")
        ref_plan = _plan(ref)
        # without prices only the small regularisation (1e-5 per (100 kW)²) makes the optimum
        # unique, so the powers are flat to ~0.1 kW at the solvers' tolerance: compare the
        # optimum and the temperatures it plans for the comfort zones (a server room inside its
        # band costs nothing either way)
        bi = building.building_idx
        assert ours.objective == pytest.approx(ref.objective, rel=1e-6)
        assert ours.cost_terms["comfort_k2"] == pytest.approx(ref.cost_terms["comfort_k2"],
                                                              rel=1e-5)
        np.testing.assert_allclose(_plan(ours)["theta_degc"][:, bi],
                                   ref_plan["theta_degc"][:, bi], rtol=0, atol=1e-3)


def test_a_weight_the_building_cannot_take_is_refused(building) -> None:
    from services.controller.solving import check_weight_monetary
    from shared.errors import InvalidInput

    data = building.model_dump()
    data["ocp"]["weight_monetary"] = 0.0
    zero = Building.model_validate(data)
    assert check_weight_monetary(zero, 0.0) == 0.0
    with pytest.raises(InvalidInput, match="weight is 0"):
        check_weight_monetary(zero, 0.01)
