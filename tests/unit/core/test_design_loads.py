"""Design loads and capacities (services.orchestrator.building.design_loads): hand calculations, the percentile, the
twin's physics against an independent SciPy steady state, the written description."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy.linalg import solve

from services.orchestrator.building.design_loads import (
    DesignResult,
    ZoneDesign,
    _without_previous_design,
    bump_minor,
    capacity_kw,
    cooling_load_series_kw,
    design,
    design_building_yaml,
    design_load_kw,
    gains_kw,
    heating_load_series_kw,
    setpoints_degc,
    steady_plant_heat_kw,
    with_capacities,
)
from services.orchestrator.run.identify import building_yaml
from shared.boundary.build import column_units
from shared.building import Building, load_building
from shared.errors import InvalidInput


@pytest.fixture(scope="module")
def building() -> Building:
    return load_building()


def boundary_rows(building: Building, n: int = 1, /, **values: float) -> pd.DataFrame:
    """``n`` rows of every data-set column; zeros unless given."""
    index = pd.date_range("2023-01-15", periods=n, freq="30min", tz="UTC", name="time_utc")
    frame = pd.DataFrame(0.0, index=index, columns=list(column_units(building)))
    for col, v in values.items():
        frame[col] = v
    return frame


# --- hand calculations -------------------------------------------------------------------------


def test_heating_load_of_office_north_by_hand(building: Building) -> None:
    """office_north at θ_air = −10 °C, θ_ground = 8 °C, nobody in (no ventilation), no sun.

    C = 30 kWh/K, α = 0.2, τ = 2 h → H_am = 0.2·0.8·30/2 = 2.4 kW/K. H_air = 1.2 kW/K: 0.48 on
    the air node, 0.72 on the mass node; H_ground = 0.4 kW/K; heat 20 % to air, 80 % to mass.
    Neighbours office_south and workshop are at 22 °C like the zone: no coupling flow.
    Try Q = 46.8 kW with the air node at 22 °C:
      mass node: T_m = 22 + (0.72·(−32) + 0.4·(−14) + 0.8·46.8) / (0.72 + 0.4 + 2.4)
                     = 22 + (−23.04 − 5.6 + 37.44) / 3.52 = 22 + 8.8 / 3.52 = 24.5 °C
      air node:  0.2·46.8 + 0.48·(−10 − 22) + 2.4·(24.5 − 22) = 9.36 − 15.36 + 6.0 = 0  ✓
      mass node: 0.72·(−34.5) + 0.4·(8 − 24.5) + 0.8·46.8 + 2.4·(22 − 24.5)
               = −24.84 − 6.6 + 37.44 − 6.0 = 0  ✓
    So Q = 46.8 kW = 15.36 (air node) + 24.84 (walls) + 6.6 (ground).
    The heating case ignores plug loads, occupants and sun, so they are set high here.
    """
    frame = boundary_rows(building, theta_air_degc=-10.0, theta_ground_degc=8.0, occupancy=0.0,
                          p_dem_kw=-400.0, irr_facade_office_north_w_m2=500.0)
    q = heating_load_series_kw(building, frame)
    i = building.zone_names.index("office_north")
    np.testing.assert_allclose(q[0, i], 46.8, rtol=1e-12)
    assert (q[0, building.server_idx] == 0).all()      # server rooms have no heating


def test_cooling_load_of_server_1_by_hand(building: Building) -> None:
    """server_1 (set-point 21 °C) at θ_air = 30 °C with 30 kW of metered server load.

    C = 4 kWh/K → H_am = 0.2·0.8·4/2 = 0.32 kW/K; H_air = 0.05 kW/K: 0.02 air, 0.03 mass; no
    ground. Neighbour emissions_lab at 22 °C through β = 0.3 kW/K: +0.3 kW.
    D = 0.03 + 0.32 = 0.35, H_am/D = 0.9142857.
    G = 0.02·9 + 0.3 + 0.9142857·(0.03·9) = 0.18 + 0.3 + 0.2468571 = 0.7268571 kW
    Q_cool + Q_server = −G / (0.2 + 0.8·0.9142857) = −0.7268571 / 0.9314286 = −0.7803681 kW
    Q_cool = −0.7803681 − 30 = −30.7803681 kW: the servers' heat plus what air, walls and the
    neighbour bring in (0.18 + 0.03·(30 − T_m) + 0.3 with T_m = 19.98773 °C).
    """
    frame = boundary_rows(building, theta_air_degc=30.0, theta_ground_degc=12.0, occupancy=0.0,
                          p_dem_kw=-300.0, p_server_1_kw=-30.0, p_server_2_kw=-20.0)
    q = cooling_load_series_kw(building, frame)
    i = building.zone_names.index("server_1")
    np.testing.assert_allclose(q[0, i], 30.7803681, rtol=1e-7)


def test_gains_follow_the_twin(building: Building) -> None:
    """Plug heat 40 % of (|P_dem| − ΣP_server) by floor; occupants 0.1 kW/person; sun A·g·I."""
    frame = boundary_rows(building, occupancy=0.5, p_dem_kw=-300.0, p_server_1_kw=-30.0,
                          p_server_2_kw=-20.0, irr_facade_office_south_w_m2=400.0)
    g = gains_kw(building, frame)
    i = building.zone_names.index("office_south")
    floor_building = 1500 + 1500 + 3500 + 3000 + 1300 + 800 + 900
    np.testing.assert_allclose(g.q_plug_kw[0, i], 0.4 * 250.0 * 1500 / floor_building)
    np.testing.assert_allclose(g.q_occupants_kw[0, i], 0.1 * 0.0667 * 1500 * 0.5)
    np.testing.assert_allclose(g.q_sun_kw[0, i], 180 * 0.5 * 400 / 1000)
    np.testing.assert_allclose(g.h_vent_kw_per_k[0, i], 0.3 * 1.2 * 0.5)
    np.testing.assert_allclose(g.q_server_kw[0, building.server_idx], [30.0, 20.0])
    assert g.q_plug_kw[0, building.server_idx].sum() == 0


# --- the twin's physics: an independent steady state ------------------------------------------


def twin_steady_state(building: Building, row: pd.Series, q_plant_kw: np.ndarray) -> np.ndarray:
    """Air and mass temperatures [°C] where the twin's two-node equations (resems_twin.c,
    ``derivatives``) are at rest, solved as one linear system of all zones with SciPy."""
    n, tw = building.n_zones, building.twin
    theta_a, theta_g, occ = row["theta_air_degc"], row["theta_ground_degc"], row["occupancy"]
    servers = list(building.server_idx)
    p_server = np.zeros(n)
    for j, i in enumerate(servers):
        p_server[i] = -row[f"p_server_{j + 1}_kw"]
    floor = np.array([z.floor_m2 if z.kind == "building" else 0.0 for z in building.zones])
    plug = tw.plug_heat_fraction * (-row["p_dem_kw"] - p_server.sum()) * floor / floor.sum()
    a = np.zeros((2 * n, 2 * n))      # unknowns: air 0..n−1, mass n..2n−1; rows: heat balances
    b = np.zeros(2 * n)
    for i, z in enumerate(building.zones):
        c = z.c_th_kwh_per_k
        h_am = z.air_fraction * c * (1 - z.air_fraction) * c / (c * tw.air_mass_time_constant_h)
        occupied = z.kind == "building"
        h_vent = tw.ventilation_factor * z.h_air_kw_per_k * occ if occupied else 0.0
        sun = z.windows_m2 * tw.window_g_value * row[f"irr_facade_{z.name}_w_m2"] / 1000
        q_occ = tw.person_sensible_kw * z.persons_per_m2 * z.floor_m2 * occ if occupied else 0.0
        q_hvac = q_plant_kw[i] + p_server[i]
        h_air_a = tw.h_air_share_on_air_node * z.h_air_kw_per_k
        h_air_m = z.h_air_kw_per_k - h_air_a
        # air node: Σ conductances·(other − self) + sources = 0
        a[i, i] -= h_vent + h_air_a + h_am
        a[i, n + i] += h_am
        b[i] -= (h_vent + h_air_a) * theta_a + plug[i] + q_occ + tw.sun_share_on_air_node * sun \
            + tw.hvac_share_on_air_node * q_hvac
        for j in range(n):
            beta = building.beta_matrix_kw_per_k[i, j]
            if j != i and beta:
                a[i, i] -= beta
                a[i, j] += beta
        # mass node
        a[n + i, n + i] -= h_air_m + z.h_ground_kw_per_k + h_am
        a[n + i, i] += h_am
        b[n + i] -= h_air_m * theta_a + z.h_ground_kw_per_k * theta_g \
            + (1 - tw.sun_share_on_air_node) * sun + (1 - tw.hvac_share_on_air_node) * q_hvac
    return solve(a, b)


@pytest.mark.parametrize("case", ["winter", "summer", "spring night"])
def test_plant_heat_holds_every_air_node_at_its_setpoint(building: Building, case: str) -> None:
    values = {
        "winter": dict(theta_air_degc=-12.0, theta_ground_degc=6.0, occupancy=0.9,
                       p_dem_kw=-320.0, p_server_1_kw=-28.0, p_server_2_kw=-25.0),
        "summer": dict(theta_air_degc=33.0, theta_ground_degc=14.0, occupancy=1.0,
                       p_dem_kw=-350.0, p_server_1_kw=-34.0, p_server_2_kw=-21.0),
        "spring night": dict(theta_air_degc=8.0, theta_ground_degc=10.0, occupancy=0.02,
                             p_dem_kw=-150.0, p_server_1_kw=-30.0, p_server_2_kw=-22.0),
    }[case]
    rng = np.random.default_rng(7)
    irr = {f"irr_facade_{z}_w_m2": float(rng.uniform(0, 600)) for z in building.zone_names}
    frame = boundary_rows(building, 1, **values, **irr)
    q = steady_plant_heat_kw(building, frame["theta_air_degc"].to_numpy(),
                             frame["theta_ground_degc"].to_numpy(), gains_kw(building, frame))
    temps = twin_steady_state(building, frame.iloc[0], q[0])
    np.testing.assert_allclose(temps[:building.n_zones], setpoints_degc(building), atol=1e-9)


# --- design condition and capacity -------------------------------------------------------------


def test_design_load_is_exceeded_in_at_most_one_percent_of_the_steps() -> None:
    rng = np.random.default_rng(1)
    x = rng.permutation(np.arange(1.0, 1001.0))
    assert design_load_kw(x) == 990.0     # 10 of 1000 steps (1 %) lie above
    for n in (150, 977, 5000):
        y = rng.gamma(2.0, 10.0, size=n)
        v = design_load_kw(y)
        assert v in y                                    # one of the series' own values
        assert (y > v).mean() <= 0.01                    # exceeded in at most 1 %
        assert (y >= v).mean() > 0.01                    # and the smallest such value
    two = np.column_stack([x, 2 * x])
    np.testing.assert_array_equal(design_load_kw(two), [990.0, 1980.0])
    assert design_load_kw(x, 100.0) == 1000.0
    with pytest.raises(InvalidInput):
        design_load_kw(x, 0.0)


def test_capacity_rounds_up_to_5_kw_and_never_below_zero() -> None:
    assert capacity_kw(46.8, 0.15) == 55.0           # 53.82 → 55
    assert capacity_kw(40.0, 0.0) == 40.0            # on a step stays there
    assert capacity_kw(100.0 / 1.15, 0.15) == 100.0  # round-off does not push it up a step
    assert capacity_kw(0.0) == 0.0
    assert capacity_kw(-3.0) == 0.0
    with pytest.raises(InvalidInput):
        capacity_kw(10.0, -0.1)


def test_design_takes_the_percentile_of_each_zone(building: Building) -> None:
    """Over 100 cold steps of rising temperature the design load is the heating load of the
    99th coldest-but-one: the load exceeded in only one step."""
    frame = boundary_rows(building, 100, theta_ground_degc=8.0, occupancy=0.0)
    frame["theta_air_degc"] = np.linspace(-15.0, 5.0, 100)
    res = design(building, frame, margin=0.15)
    series = heating_load_series_kw(building, frame)
    for i, z in enumerate(res.zones):
        if i in building.server_idx:
            assert z.heat_load_kw == 0 and z.heat_proposed_kw == 0
            continue
        np.testing.assert_allclose(z.heat_load_kw, series[1, i])   # 2nd coldest step
        assert z.heat_proposed_kw == capacity_kw(series[1, i], 0.15)
        assert z.heat_current_kw == building.zones[i].q_heat_max_kw
    # every zone's load falls with θ_air alone, so the total's percentile is the zones' sum
    np.testing.assert_allclose(res.coincident_heat_load_kw, sum(z.heat_load_kw for z in res.zones))


def test_bad_boundary_is_refused(building: Building) -> None:
    frame = boundary_rows(building).drop(columns=["theta_ground_degc"])
    with pytest.raises(InvalidInput, match="theta_ground_degc"):
        heating_load_series_kw(building, frame)
    frame = boundary_rows(building, theta_air_degc=float("nan"))
    with pytest.raises(InvalidInput, match="NaN"):
        cooling_load_series_kw(building, frame)


# --- the new description -----------------------------------------------------------------------


def _result(building: Building) -> DesignResult:
    zones = [ZoneDesign(zone=z.name, setpoint_degc=22.0, heat_load_kw=10.0 * i,
                        cool_load_kw=5.0 * i, heat_current_kw=z.q_heat_max_kw,
                        cool_current_kw=z.q_cool_max_kw,
                        heat_proposed_kw=0.0 if z.kind == "server" else 15.0 + 5 * i,
                        cool_proposed_kw=10.0 + 5 * i)
             for i, z in enumerate(building.zones)]
    return DesignResult(zones=zones, percentile=99.0, margin=0.15, steps=10,
                        coincident_heat_load_kw=1.0, coincident_cool_load_kw=1.0)


def test_version_bump() -> None:
    assert bump_minor("1.0.0") == "1.1.0"
    assert bump_minor("2.3") == "2.4.0"
    assert bump_minor("1.4.2+id.abc") == "1.5.0+id.abc"
    with pytest.raises(InvalidInput):
        bump_minor("first")


def test_written_description_is_a_loadable_copy(building: Building, tmp_path: Path) -> None:
    res = _result(building)
    prov = {"dataset": "synthetic-seed42", "years": [2021, 2022], "margin": 0.15,
            "percentile": 99.0, "created_utc": "2026-01-01T00:00:00+00:00"}
    new = with_capacities(building, res, prov)
    original = resources.files("shared.data").joinpath("building.yaml").read_text()
    text = design_building_yaml(original, new, ["dimensioned from design loads", "second"])
    path = tmp_path / "b.yaml"
    path.write_text(text)
    loaded = load_building(path)
    assert loaded.version == bump_minor(building.version)
    assert [z.q_heat_max_kw for z in loaded.zones] == [z.heat_proposed_kw for z in res.zones]
    assert [z.q_cool_max_kw for z in loaded.zones] == [z.cool_proposed_kw for z in res.zones]
    assert loaded.provenance == prov
    # a copy: everything else is unchanged, the original's comments are kept
    unchanged = {k: v for k, v in building.model_dump().items()
                 if k not in ("zones", "version", "provenance")}
    assert {k: v for k, v in loaded.model_dump().items() if k in unchanged} == unchanged
    for a, b in zip(loaded.zones, building.zones, strict=True):
        assert a.model_dump(exclude={"q_heat_max_kw", "q_cool_max_kw"}) == b.model_dump(
            exclude={"q_heat_max_kw", "q_cool_max_kw"})
    assert text.startswith("# dimensioned from design loads\n# second\n")
    assert "holiday_subdivision: HE   # Hesse" in text
    base = _without_previous_design(original.splitlines(keepends=True))
    assert len(text.splitlines()) == len(base) + 2 + 1 + len(
        yaml.safe_dump({"provenance": prov}, sort_keys=False).splitlines())
    # written again over its own output: one header and one provenance block, not two
    again = design_building_yaml(text, new, ["dimensioned from design loads", "second"])
    assert again == text
    assert again.count("provenance:") == 1


def test_a_dumped_description_is_rewritten_whole(building: Building, tmp_path: Path) -> None:
    """A description without one zone per line (as `ems identify` writes them) is dumped anew."""
    new = with_capacities(building, _result(building), {"dataset": "x"})
    text = design_building_yaml(building_yaml(building), new, ["from a dump"])
    path = tmp_path / "b.yaml"
    path.write_text(text)
    assert load_building(path).model_dump() == new.model_dump()
    assert text.startswith("# from a dump\n")
