"""RecordRules from the shipped building: bounds against a hand calculation from building.yaml,
what check() refuses (naming the field), the OpenAPI bounds and the status moves."""

from __future__ import annotations

import pytest

from services.datastore.rules import RecordRules
from services.datastore.store import STATUS_MOVES, check_status_move
from services.datastore.synthetic import synthetic_steps
from shared.building import load_building
from shared.errors import Conflict, InvalidInput
from shared.schemas.datastore import RunStatus, StepRecord

RULES = RecordRules.from_building(load_building())


def test_bounds_follow_the_building_description() -> None:
    # building.yaml: P_grid −750..1000 kW, P_bat ±49 kW, P_chp ≤ 199 kW, 750 kWp PV, battery
    # 98 kWh, the largest zone heating 190 kW and cooling 165 kW (building 1.2.0); ×2 + 1 kW
    # (rules' docstring)
    b = RULES.bounds
    assert (b["p_grid_kw"].lo, b["p_grid_kw"].hi) == (-2001.0, 2001.0)
    assert b["p_bat_kw"].hi == 99.0 and b["p_chp_kw"].hi == 399.0 and b["p_pv_kw"].hi == 1501.0
    supply = 1000 + 199 + 49 + 750
    assert b["p_dem_kw"].hi == 2 * supply + 1 and b["p_server_kw"].hi == 2 * supply + 1
    assert b["q_heat_kw"].hi == 381.0 and b["q_cool_kw"].lo == -331.0
    assert b["e_bat_kwh"].lo == pytest.approx(-0.98) and b["e_bat_kwh"].hi == pytest.approx(98.98)
    assert RULES.delivered["q_rad_kw"].hi == 1601.0
    # 9 zones, 7 heated, 2 server zones; T_s 1800 s
    assert (b["theta_degc"].width, b["q_heat_kw"].width, b["p_server_kw"].width) == (9, 7, 2)
    assert RULES.ts_s == 1800


def _rec(**changes) -> StepRecord:
    return synthetic_steps(1, seed=5, horizon=3)[0].model_copy(update=changes)


def test_synthetic_records_pass() -> None:
    for rec in synthetic_steps(50, seed=6, horizon=48):
        RULES.check(rec)


@pytest.mark.parametrize(("changes", "field"), [
    ({"theta_degc": [21.0] * 8}, "theta_degc"),
    ({"theta_degc": [21.0] * 8 + [150.0]}, "theta_degc[8]"),
    ({"theta_air_degc": -95.0}, "theta_air_degc"),
    ({"e_bat_kwh": 99.5}, "e_bat_kwh"),
    ({"e_bat_kwh": -1.0}, "e_bat_kwh"),
    ({"p_grid_kw": 2002.0}, "p_grid_kw"),
    ({"q_heat_kw": [0.0] * 9}, "q_heat_kw"),
    ({"p_server_kw": [-10.0]}, "p_server_kw"),
    ({"eps_tilde_horizon": [[0.0] * 9, [0.0] * 8]}, "eps_tilde_horizon[1]"),
    ({"eps_tilde_horizon": [[0.0] * 9] * 337}, "eps_tilde_horizon"),
    ({"residual_prev": [0.0] * 8 + [191.0]}, "residual_prev[8]"),
    ({"delivered": {"p_grid_kw": "much"}}, "delivered.p_grid_kw"),
    ({"delivered": {"q_cool_kw": [0.0] * 9 + [0.0]}}, "delivered.q_cool_kw"),
])
def test_check_refuses_naming_the_field(changes, field) -> None:
    with pytest.raises(InvalidInput) as err:
        RULES.check(_rec(**changes), where="steps[2].")
    assert err.value.extra["field"] == f"steps[2].{field}"
    assert err.value.extra["step"] == 0


def test_bounds_are_inclusive() -> None:
    RULES.check(_rec(p_grid_kw=2001.0, e_bat_kwh=98.98, theta_air_degc=-90.0))


def test_openapi_schema_carries_the_bounds() -> None:
    schema = RULES.record_json_schema(StepRecord.model_json_schema())
    props = schema["properties"]
    assert props["theta_degc"]["minItems"] == props["theta_degc"]["maxItems"] == 9
    assert props["q_heat_kw"]["maxItems"] == 7 and props["p_server_kw"]["minItems"] == 2
    assert props["q_heat_kw"]["items"] == {"type": "number", "minimum": -381.0, "maximum": 381.0}
    assert (props["p_grid_kw"]["minimum"], props["p_grid_kw"]["maximum"]) == (-2001.0, 2001.0)
    horizon = next(m for m in props["eps_tilde_horizon"]["anyOf"] if m.get("type") == "array")
    assert horizon["maxItems"] == 336 and horizon["items"]["minItems"] == 9
    residual = next(m for m in props["residual_prev"]["anyOf"] if m.get("type") == "array")
    assert residual["items"]["maximum"] == 190.0
    delivered = next(m for m in props["delivered"]["anyOf"] if m.get("type") == "object")
    assert set(delivered["properties"]) == {"q_heat_kw", "q_cool_kw", "p_bat_kw", "p_chp_kw",
                                            "q_rad_kw", "p_grid_kw"}
    assert props["step"]["minimum"] == 0


MOVES = [("created", "running"), ("running", "finished"), ("running", "failed"),
         ("failed", "running")]


@pytest.mark.parametrize("current", list(RunStatus))
@pytest.mark.parametrize("new", list(RunStatus))
def test_status_moves(current: RunStatus, new: RunStatus) -> None:
    allowed = current is new or (current.value, new.value) in MOVES
    if allowed:
        check_status_move("r", current, new)
    else:
        with pytest.raises(Conflict) as err:
            check_status_move("r", current, new)
        assert err.value.extra["field"] == "status"
    assert STATUS_MOVES[RunStatus.finished] == frozenset()
