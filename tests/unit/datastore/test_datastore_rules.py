"""RecordRules from the shipped building: every rule's limits computed here from the building
description as loaded (its plausible ranges, plant and zone limits), each checked at its edge
(accepted) and just beyond (refused naming the field); the OpenAPI bounds and the status
moves."""

from __future__ import annotations

from typing import Any

import pytest

from services.datastore.rules import (
    E_BAT_TOLERANCE_FRACTION,
    POWER_LIMIT_MULTIPLE,
    POWER_TOLERANCE_KW,
    RecordRules,
)
from services.datastore.store import STATUS_MOVES, check_status_move
from services.datastore.synthetic import synthetic_steps
from shared.building import load_building
from shared.errors import Conflict, InvalidInput
from shared.schemas.datastore import COST_TERMS, DEGRADED_FLAGS, Move, RunStatus, StepRecord

B = load_building()
RULES = RecordRules.from_building(B)
TOL = POWER_TOLERANCE_KW
X = POWER_LIMIT_MULTIPLE
BEYOND = 0.01
"""How far past an edge a refused value lies [the field's unit]."""


def _edges() -> list[tuple[tuple[Any, ...], float, float]]:
    """(where in a record, lowest, highest accepted value), from the building description."""
    p = B.plant
    heated = [z for z in B.zones if z.kind.value == "building"]
    n_server = len(B.server_idx)
    zone_lo, zone_hi = B.plausible.theta_zone_degc
    air_lo, air_hi = B.plausible.theta_air_degc
    width_k = zone_hi - zone_lo
    supply_kw = p.p_grid_max_kw + p.p_chp_max_kw + p.p_bat_max_kw + p.pv_peak_kwp
    cap = p.e_bat_capacity_kwh
    grid = (X * p.p_grid_min_kw - TOL, X * p.p_grid_max_kw + TOL)
    out: list[tuple[tuple[Any, ...], float, float]] = []
    for i in (0, B.n_zones - 1):
        out += [(("theta_degc", i), zone_lo, zone_hi), (("x_hat_next_degc", i), zone_lo, zone_hi),
                (("eps_tilde_0", i), -width_k, width_k), (("residual_prev", i), -width_k, width_k),
                (("eps_tilde_horizon", 1, i), -width_k, width_k)]
    out += [(("theta_air_degc",), air_lo, air_hi),
            (("e_bat_kwh",), -E_BAT_TOLERANCE_FRACTION * cap,
             cap + E_BAT_TOLERANCE_FRACTION * cap),
            (("p_dem_kw",), -supply_kw - TOL, TOL),
            (("p_pv_kw",), -TOL, X * p.pv_peak_kwp + TOL),
            (("p_bat_kw",), -p.p_bat_max_kw - TOL, p.p_bat_max_kw + TOL),
            (("p_chp_kw",), -TOL, p.p_chp_max_kw + TOL),
            (("p_grid_kw",), *grid),
            (("delivered", "p_bat_kw"), -X * p.p_bat_max_kw - TOL, X * p.p_bat_max_kw + TOL),
            (("delivered", "p_chp_kw"), -TOL, X * p.p_chp_max_kw + TOL),
            (("delivered", "q_rad_kw"), -TOL, X * p.q_rad_max_kw + TOL),
            (("delivered", "p_grid_kw"), *grid),
            (("next_move", "p_bat_kw"), -p.p_bat_max_kw - TOL, p.p_bat_max_kw + TOL),
            (("next_move", "p_chp_kw"), -TOL, p.p_chp_max_kw + TOL),
            (("next_move", "q_rad_kw"), -TOL, p.q_rad_max_kw + TOL)]
    out += [(("p_server_kw", j), -supply_kw - TOL, TOL) for j in range(n_server)]
    for j, z in enumerate(heated):   # heating ≥ 0, within each zone's own capacity
        out += [(("q_heat_kw", j), -TOL, z.q_heat_max_kw + TOL),
                (("next_move", "q_heat_kw", j), -TOL, z.q_heat_max_kw + TOL),
                (("delivered", "q_heat_kw", j), -TOL, X * z.q_heat_max_kw + TOL)]
    for i, z in enumerate(B.zones):   # cooling ≤ 0, within each zone's own capacity
        out += [(("q_cool_kw", i), -z.q_cool_max_kw - TOL, TOL),
                (("next_move", "q_cool_kw", i), -z.q_cool_max_kw - TOL, TOL),
                (("delivered", "q_cool_kw", i), -X * z.q_cool_max_kw - TOL, TOL)]
    return out


EDGES = _edges()


def _record() -> dict[str, Any]:
    rec = synthetic_steps(2, seed=5, horizon=3)[1]
    move = Move(q_heat_kw=[0.0] * len(B.building_idx), q_cool_kw=[0.0] * B.n_zones,
                p_bat_kw=0.0, p_chp_kw=0.0, q_rad_kw=0.0, p_grid_kw=0.0)
    n_b = len(B.building_idx)
    delivered = {"q_heat_kw": [0.0] * n_b, "q_cool_kw": [0.0] * B.n_zones, "p_bat_kw": 0.0,
                 "p_chp_kw": 0.0, "q_rad_kw": 0.0, "p_grid_kw": 0.0}
    return {**rec.model_dump(), "next_move": move.model_dump(), "delivered": delivered}


def _with(where: tuple[Any, ...], value: float) -> StepRecord:
    data = _record()
    *path, last = where
    target: Any = data
    for key in path:
        target = target[key]
    target[last] = value
    return StepRecord.model_validate(data)


def _field(where: tuple[Any, ...]) -> str:
    name = ".".join(str(w) for w in where if isinstance(w, str))
    return name + "".join(f"[{w}]" for w in where if isinstance(w, int))


def test_the_base_record_passes() -> None:
    RULES.check(StepRecord.model_validate(_record()))
    for rec in synthetic_steps(50, seed=6, horizon=48):
        RULES.check(rec)


@pytest.mark.parametrize(("where", "lo", "hi"), EDGES, ids=[_field(e[0]) for e in EDGES])
def test_each_bound_holds_at_its_edges_and_refuses_beyond(where, lo, hi) -> None:
    RULES.check(_with(where, lo))
    RULES.check(_with(where, hi))
    for beyond in (lo - BEYOND, hi + BEYOND):
        with pytest.raises(InvalidInput) as err:
            RULES.check(_with(where, beyond), where="steps[2].")
        assert err.value.extra["field"] == f"steps[2].{_field(where)}"
        assert err.value.extra["step"] == 1


def test_the_fuzzers_values_are_refused() -> None:
    """What schemathesis stored before the bounds meant something (issue 26, item 2)."""
    for where, value in [(("theta_degc", 0), -82.6), (("theta_degc", 3), 84.0),
                         (("q_heat_kw", 0), -128.7), (("q_cool_kw", 0), 24.7),
                         (("p_server_kw", 0), -2628.0)]:
        with pytest.raises(InvalidInput):
            RULES.check(_with(where, value))


@pytest.mark.parametrize(("changes", "field"), [
    ({"theta_degc": [21.0] * 8}, "theta_degc"),
    ({"q_heat_kw": [0.0] * 9}, "q_heat_kw"),
    ({"p_server_kw": [-10.0]}, "p_server_kw"),
    ({"eps_tilde_horizon": [[0.0] * 9, [0.0] * 8]}, "eps_tilde_horizon[1]"),
    ({"eps_tilde_horizon": [[0.0] * 9] * 337}, "eps_tilde_horizon"),
    ({"delivered": {"p_grid_kw": "much"}}, "delivered.p_grid_kw"),
    ({"delivered": {"q_cool_kw": [0.0] * 9 + [0.0]}}, "delivered.q_cool_kw"),
    ({"cost_terms": {"energy_eur": 1.0}}, "cost_terms.energy_eur"),
    ({"degraded": ["estimator_unreachable: down"]}, "degraded[0]"),
    ({"degraded": ["solver_failed:no space"]}, "degraded[0]"),
    ({"degraded": ["solver_failed\n"]}, "degraded[0]"),
])
def test_check_refuses_naming_the_field(changes, field) -> None:
    with pytest.raises(InvalidInput) as err:
        RULES.check(synthetic_steps(1, seed=5, horizon=3)[0].model_copy(update=changes),
                    where="steps[2].")
    assert err.value.extra["field"] == f"steps[2].{field}"


def test_the_documented_keys_and_flags_pass() -> None:
    rec = synthetic_steps(1, seed=5, horizon=3)[0]
    RULES.check(rec.model_copy(update={
        "cost_terms": dict.fromkeys(COST_TERMS, 1.0),
        "degraded": [*DEGRADED_FLAGS, *(f"{f}: why\nand more" for f in DEGRADED_FLAGS)]}))


def test_openapi_schema_carries_the_bounds() -> None:
    schema = RULES.record_json_schema(StepRecord.model_json_schema())
    props = schema["properties"]
    heated = [z for z in B.zones if z.kind.value == "building"]
    assert props["theta_degc"]["minItems"] == props["theta_degc"]["maxItems"] == B.n_zones
    assert props["q_heat_kw"]["maxItems"] == len(heated)
    assert props["p_server_kw"]["minItems"] == len(B.server_idx)
    # one bound per zone (JSON Schema 2020-12 prefixItems), as check() applies
    assert props["q_heat_kw"]["prefixItems"] == [
        {"type": "number", "minimum": -TOL, "maximum": z.q_heat_max_kw + TOL} for z in heated]
    assert [p["minimum"] for p in props["q_cool_kw"]["prefixItems"]] == [
        -z.q_cool_max_kw - TOL for z in B.zones]
    lo, hi = B.plausible.theta_zone_degc
    assert props["theta_degc"]["items"] == {"type": "number", "minimum": lo, "maximum": hi}
    horizon = next(m for m in props["eps_tilde_horizon"]["anyOf"] if m.get("type") == "array")
    assert horizon["maxItems"] == 336 and horizon["items"]["minItems"] == B.n_zones
    delivered = next(m for m in props["delivered"]["anyOf"] if m.get("type") == "object")
    assert set(delivered["properties"]) == {"q_heat_kw", "q_cool_kw", "p_bat_kw", "p_chp_kw",
                                            "q_rad_kw", "p_grid_kw"}
    assert props["cost_terms"]["propertyNames"] == {"enum": list(COST_TERMS)}
    assert props["degraded"]["items"]["pattern"].startswith("^(?:boundary_not_good|")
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
