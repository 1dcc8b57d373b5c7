"""Draft mappings (``shared.fieldmap.draft``): names matched to the API's, units converted
with pint (checked against the textbook formulas), and a draft refused by ``check`` as one."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.gateway.discover import Discovery, _point
from shared.building import load_building
from shared.fieldmap.draft import ApiPoints, api_unit, draft_problem, name_key, scale_offset
from shared.fieldmap.examples import example_mapping
from shared.fieldmap.mapping import MappingError, Protocol, parse_mapping


@pytest.mark.parametrize(("unit", "api", "to_api"), [
    ("degrees-fahrenheit", "degC", lambda f: (f - 32.0) * 5.0 / 9.0),
    ("degreesKelvin", "degC", lambda k: k - 273.15),
    ("°C", "degC", lambda c: c),
    ("CEL", "degC", lambda c: c),
    ("watts", "kW", lambda w: w / 1000.0),
    ("MW", "kW", lambda mw: mw * 1000.0),
    ("KWT", "kW", lambda kw: kw),
    ("watt-hours", "kWh", lambda wh: wh / 1000.0),
    ("megawatt-hours", "kWh", lambda mwh: mwh * 1000.0),
])
def test_units_convert_to_the_apis(unit: str, api: str, to_api) -> None:
    conv = scale_offset(unit, api)
    assert conv is not None
    scale, offset = conv
    for x in (-40.0, 0.0, 21.5, 451.0):
        assert x * scale + offset == pytest.approx(to_api(x), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize(("unit", "api"), [("degreesCelsius", "kW"), ("furlongs", "kW"),
                                           ("", "degC"), ("kilowatts", "")])
def test_unknown_or_incompatible_units_are_not_guessed(unit: str, api: str) -> None:
    assert scale_offset(unit, api) is None


def test_names_match_the_api_points() -> None:
    api = ApiPoints(load_building())
    assert api.match("theta_degc[hall_a]") == "theta_degc[hall_a]"
    assert api.match("THETA_DEGC.HALL_A") == "theta_degc[hall_a]"
    assert api.match("delivered/q_cool_kw/server_1") == "delivered.q_cool_kw[server_1]"
    assert api.match("Heartbeat") == "heartbeat"
    assert api.match("supply_fan_speed") is None
    assert name_key("a--b[c]") == "a_b_c"
    assert api_unit("delivered.p_grid_kw") == "kW" and api_unit("e_bat_kwh") == "kWh"
    assert api_unit("alive_counter") == ""


def test_a_point_in_fahrenheit_gets_scale_and_offset() -> None:
    api = ApiPoints(load_building())
    found = Discovery(source="test")
    entry = _point(api, "theta_air_degc", "dev", {"object_type": "analog-input", "instance": 3},
                   "degrees-fahrenheit", found, writable=False)
    assert entry is not None
    assert entry["unit"] == "degC"
    assert entry["scale"] == pytest.approx(5 / 9) and entry["offset"] == pytest.approx(-160 / 9)
    # a set-point on a read-only object is not mapped, and the draft says why
    assert _point(api, "p_chp_kw", "dev", {"object_type": "analog-input", "instance": 9}, "kW",
                  found, writable=False) is None
    assert "read-only" in found.notes[0]


def _draft(tmp_path: Path) -> Path:
    building = load_building()
    data = example_mapping(building, Protocol.modbus_tcp)
    data["points"] = data["points"][:3]      # the signals only
    data["draft"] = {"source": "test", "unmapped": ["theta_degc[hall_a]", "p_chp_kw"],
                     "found": [{"table": "input", "register": 0, "raw": 1}]}
    path = tmp_path / "draft.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_a_draft_is_refused_as_one(tmp_path: Path) -> None:
    path = _draft(tmp_path)
    data = yaml.safe_load(path.read_text())
    assert "2 API point(s) still unmapped" in (draft_problem(data) or "")
    with pytest.raises(MappingError) as err:
        parse_mapping(data, load_building())
    assert err.value.problems[0].startswith("draft: ")
    assert len(err.value.problems) == 1      # the rest is valid
    # a bad entry beside the draft block is still named, after it (no crash)
    data["points"][0]["address"] = {"table": "holding", "register": -1}
    with pytest.raises(MappingError) as err:
        parse_mapping(data)
    first, *rest = err.value.problems
    assert first.startswith("draft: ") and rest
    assert all(r.startswith("points[0] 'heartbeat'") for r in rest)
    assert draft_problem({"version": 1}) is None


def test_mapping_check_names_a_draft(tmp_path: Path) -> None:
    path = _draft(tmp_path)
    done = subprocess.run([sys.executable, "-m", "shared.fieldmap.mapping", "check", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "not yet complete" in lines[0] and "Traceback" not in done.stderr
