"""Commissioning's judgement of one reading (``services.gateway.commission``): qualities,
the building's bounds, and JSON without non-finite numbers."""

from __future__ import annotations

import json
import math

import pytest

from services.gateway.commission import PointCheck, WriteTest, building_bounds, judge
from shared.building import load_building
from shared.fieldmap.examples import load_example
from shared.fieldmap.mapping import Point, Protocol


def _check(pid: str) -> tuple[PointCheck, Point]:
    building = load_building()
    m = load_example(Protocol.modbus_tcp, building)
    p = m.point(pid)
    return PointCheck(point=p.id, device=p.device, kind=p.kind.value, unit=p.unit,
                      valid_range=p.valid_range,
                      bounds=building_bounds(building).get(p.id)), p


@pytest.mark.parametrize(("raw", "quality"), [(2150.0, "good"), (9000.0, "out_of_range"),
                                              (math.nan, "not_a_number")])
def test_a_zone_temperature_is_judged(raw: float, quality: str) -> None:
    check, point = _check("theta_degc[hall_a]")     # int16 × 0.01 °C, valid [-20, 60]
    judge(check, point, raw, None)
    assert check.quality == quality and check.reachable
    if quality == "good":
        assert check.value == pytest.approx(21.5) and check.ok


def test_the_buildings_bounds_judge_what_the_mapping_does_not() -> None:
    building = load_building()
    bounds = building_bounds(building)
    assert bounds["theta_degc[hall_a]"] == building.plausible.theta_zone_degc
    assert bounds["theta_air_degc"] == building.plausible.theta_air_degc
    assert bounds["e_bat_kwh"] == (0.0, building.plant.e_bat_capacity_kwh)
    assert bounds["p_chp_kw"] == (0.0, building.plant.p_chp_max_kw)
    check, point = _check("p_pv_kw")
    check.valid_range = None                        # only the building's sign is left
    judge(check, point, -3.0, None)
    assert check.quality == "implausible" and not check.ok


def test_a_refused_point_was_reached_and_fails() -> None:
    check, point = _check("p_dem_kw")
    judge(check, point, None, "Modbus exception 2 reading input 12+2")
    assert check.reachable and check.quality == "refused" and not check.ok
    assert "exception 2" in (check.error or "")


def test_json_has_no_non_finite_numbers() -> None:
    check, _ = _check("p_pv_kw")
    check.bounds = (0.0, math.inf)
    check.write = WriteTest(requested=math.nan, error="not read")
    data = json.loads(json.dumps(check.as_json(), allow_nan=False))
    assert data["bounds"] == [0.0, None] and data["write"]["requested"] is None
    assert data["ok"] is False
