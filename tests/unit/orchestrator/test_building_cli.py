"""``ems building design-loads``: the table, --json, --write and bad input, on a small data set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import typer
from typer.testing import CliRunner

from services.orchestrator.building.design_loads import bump_minor, design
from services.orchestrator.cli.building_cli import register
from shared.boundary.build import column_units
from shared.boundary.store import write_year
from shared.building import Building, load_building

DATASET = "tiny"


def _year(building: Building, year: int, seed: int) -> pd.DataFrame:
    """Two weeks of a made-up year: a cold and a warm week, all columns of the data set."""
    index = pd.date_range(f"{year}-01-10", periods=14 * 48, freq="30min", tz="UTC",
                          name="time_utc")
    rng = np.random.default_rng(seed)
    frame = pd.DataFrame(0.0, index=index, columns=list(column_units(building)))
    t = np.arange(len(index))
    frame["theta_air_degc"] = np.where(t < 7 * 48, -8.0, 28.0) + 4 * np.sin(2 * np.pi * t / 48)
    frame["theta_ground_degc"] = 9.0
    frame["occupancy"] = rng.uniform(0, 1, len(index))
    frame["p_server_1_kw"] = -30.0
    frame["p_server_2_kw"] = -22.0
    frame["p_dem_kw"] = -250.0 + rng.normal(0, 20, len(index))
    for z in building.zone_names:
        frame[f"irr_facade_{z}_w_m2"] = np.maximum(0, 400 * np.sin(2 * np.pi * t / 48))
    return frame


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    b = load_building()
    for year in (2021, 2022):
        write_year(_year(b, year, year), DATASET, year, root, building=b, kind="imported",
                   seed=None, sources={"test": "made up"})
    return root


@pytest.fixture
def invoke(data_dir: Path):
    app = typer.Typer()
    register(app)
    runner = CliRunner()

    def run(*args: str):
        return runner.invoke(app, ["building", "design-loads", "--dataset", DATASET,
                                   "--data-dir", str(data_dir), *args], env={"COLUMNS": "120"})
    return run


def test_json_gives_the_design_of_the_chosen_years(invoke, data_dir: Path) -> None:
    res = invoke("--years", "2021", "2022", "--margin", "0.2", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    b = load_building()
    frame = pd.concat([_year(b, y, y) for y in (2021, 2022)])
    expected = design(b, frame, margin=0.2)
    assert out["years"] == [2021, 2022] and out["steps"] == len(frame) and out["margin"] == 0.2
    for got, want in zip(out["zones"], expected.zones, strict=True):
        assert got["zone"] == want.zone
        assert got["heat_proposed_kw"] == want.heat_proposed_kw
        assert got["cool_proposed_kw"] == want.cool_proposed_kw
        assert got["heat_current_kw"] == b.zones[b.zone_names.index(want.zone)].q_heat_max_kw
    one = json.loads(invoke("--years", "2021", "--json").output)
    assert one["steps"] == len(frame) // 2


def test_table_and_write(invoke, tmp_path: Path) -> None:
    path = tmp_path / "designed.yaml"
    res = invoke("--years", "2021", "2022", "--write", str(path))
    assert res.exit_code == 0, res.output
    assert "office_north" in res.output and "proposed" in res.output
    row = next(line for line in res.output.splitlines() if "server_1" in line)
    assert row.split("│")[5].strip() == "0"             # no heating proposed in a server room
    new = load_building(path)
    old = load_building()
    assert new.version == bump_minor(old.version)
    prov = new.provenance
    assert prov is not None
    assert prov["dataset"] == DATASET and prov["years"] == [2021, 2022]
    assert prov["margin"] == 0.15 and prov["percentile"] == 99.0
    assert prov["base_building"]["fingerprint"] == old.fingerprint()
    assert all(z.q_heat_max_kw == 0 for z in new.zones if z.kind == "server")
    assert [z.q_cool_max_kw for z in new.zones] != [z.q_cool_max_kw for z in old.zones]
    assert path.read_text().startswith("# Zone capacities dimensioned by `ems building")


@pytest.mark.parametrize(("args", "message"), [
    (("--years", "2021", "twenty"), "unexpected argument"),
    (("--years", "2021", "2021"), "twice"),
    (("--years", "2030"), "no year 2030"),
])
def test_bad_input_is_refused(invoke, args: tuple[str, ...], message: str) -> None:
    res = invoke(*args)
    assert res.exit_code == 2
    assert message in res.output
