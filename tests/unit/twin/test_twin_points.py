"""Pure parts of the twin: layout parsing, points, input validation, plant rules."""

from __future__ import annotations

import numpy as np
import pytest

from services.twin.engine import Command
from services.twin.fmu_model import layout, model_description_xml
from services.twin.plant import actuate, battery_step
from shared.building import load_building
from shared.errors import InvalidInput
from shared.schemas.gateway import Inputs
from shared.schemas.points import input_bounds, points, validate_inputs

B = load_building()


def test_layout_parsed_from_the_c_header():
    lay = layout()
    assert lay.max_zones >= B.n_zones
    names = [s.name for s in lay.global_params]
    assert "air_mass_time_constant_h" in names and "eta_bat_charge" in names
    vrs = [s.vr for s in (*lay.global_params, *lay.global_inputs, *lay.global_outputs)]
    assert len(vrs) == len(set(vrs))
    offs = [s.vr for s in (*lay.zone_params, *lay.zone_inputs, *lay.zone_outputs)]
    assert len(offs) == len(set(offs)) and max(offs) < lay.zone_stride


def test_model_description_lists_every_zone():
    xml = model_description_xml(B)
    for z in B.zone_names:
        assert f'name="theta_degc[{z}]"' in xml
    assert xml.count('causality="input"') == 7 + len(B.building_idx) + 2 * B.n_zones + len(B.server_idx)


def test_points_and_bounds_follow_the_description():
    pts = {p.name: p for p in points(B).points}
    for z in B.zones:
        assert pts[f"q_cool_kw[{z.name}]"].lower == -z.q_cool_max_kw
    assert set(input_bounds(B)) <= set(pts)


def _inputs(**kw):
    nb = len(B.building_idx)
    return Inputs.model_validate({"step": 0, "q_heat_kw": [0.0] * nb, "q_cool_kw": [0.0] * B.n_zones,
                                  "p_bat_kw": 0.0, "p_chp_kw": 0.0, **kw})


def test_validate_inputs_names_the_point():
    with pytest.raises(InvalidInput, match=r"q_cool_kw\[server_2\]"):
        validate_inputs(B, _inputs(q_cool_kw=[0.0] * (B.n_zones - 1) + [-999.0]))
    cmd = validate_inputs(B, _inputs(p_bat_kw=B.plant.p_bat_max_kw))  # on the bound is fine
    assert cmd.p_bat_kw == B.plant.p_bat_max_kw


def test_boiler_and_chp_split_by_hand():
    nb = len(B.building_idx)
    act = actuate(B, Command(np.full(nb, 30.0), np.zeros(B.n_zones), 0.0, 67.7))
    assert act.q_chp_kw == pytest.approx(100.0)
    assert act.q_rad_kw == pytest.approx(30.0 * nb - 100.0)
    assert act.q_dump_kw == 0.0
    # more CHP heat than demand: no boiler heat
    act = actuate(B, Command(np.full(nb, 1.0), np.zeros(B.n_zones), 0.0, 199.0))
    assert act.q_rad_kw == 0.0
    # ... the emergency cooler rejects the rest: 199 / 0.677 = 293.9 kW of heat, 7 kW taken
    assert act.q_dump_kw == pytest.approx(199.0 / 0.677 - 1.0 * nb)
    assert act.p_chp_kw == 199.0


def test_beyond_the_coolers_capacity_the_chp_is_turned_down():
    nb = len(B.building_idx)
    small = B.model_copy(update={"plant": B.plant.model_copy(update={"q_dump_max_kw": 100.0})})
    act = actuate(small, Command(np.full(nb, 1.0), np.zeros(B.n_zones), 0.0, 199.0))
    # the zones take 7 kW, the cooler 100 kW: the CHP makes 107 kW of heat, 107 · 0.677 kW_el
    assert act.q_chp_kw == pytest.approx(107.0) and act.q_dump_kw == pytest.approx(100.0)
    assert act.p_chp_kw == pytest.approx(107.0 * 0.677)
    assert act.q_rad_kw == 0.0


def test_battery_by_hand():
    p, e = battery_step(B, 87.0, 49.0, 0.5, 0.95, 0.95)
    assert e == pytest.approx(88.0) and p == pytest.approx(1.0 / (0.95 * 0.5))
    p, e = battery_step(B, 11.0, -49.0, 0.5, 0.95, 0.95)
    assert e == pytest.approx(10.0) and p == pytest.approx(-1.0 * 0.95 / 0.5)
