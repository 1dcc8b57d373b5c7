"""A user-supplied FMU through a YAML mapping (issue 3 item 4).

The "user FMU" is the twin FMU assembled for the building, addressed only by its variable
names through a mapping file, plus broken variants of FMU and mapping.
"""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
import yaml

from services.twin.engine import BoundaryRow, Command, EngineOptions
from services.twin.fmu_model import FmuTwinEngine
from services.twin.mapped_fmu import MappedFmuFactory
from shared.errors import InvalidInput


def full_mapping(building) -> dict:
    names = building.zone_names
    boundary = {n: {"variable": n, "unit": u} for n, u in [
        ("theta_air_degc", "degC"), ("theta_ground_degc", "degC"), ("p_dem_kw", "kW"),
        ("p_pv_kw", "kW"), ("occupancy", "1")]}
    boundary |= {f"p_server_kw[{names[i]}]": {"variable": f"p_server_kw[{names[i]}]", "unit": "kW"}
                 for i in building.server_idx}
    boundary |= {f"irr_facade_w_m2[{z}]": {"variable": f"irr_facade_w_m2[{z}]", "unit": "W/m2"}
                 for z in names}
    inputs = {f"q_heat_kw[{names[i]}]": {"variable": f"q_heat_kw[{names[i]}]", "unit": "kW"}
              for i in building.building_idx}
    inputs |= {f"q_cool_kw[{z}]": {"variable": f"q_cool_kw[{z}]", "unit": "kW"} for z in names}
    inputs |= {"p_bat_kw": {"variable": "p_bat_kw", "unit": "kW"},
               "p_chp_kw": {"variable": "p_chp_kw", "unit": "kW"}}
    outputs = {f"theta_degc[{z}]": {"variable": f"theta_air_node_degc[{z}]", "unit": "degC"}
               for z in names}
    outputs["e_bat_kwh"] = {"variable": "e_bat_kwh", "unit": "kWh"}
    return {"boundary": boundary, "inputs": inputs, "outputs": outputs}


def _factory(tmp_path, building, fmu_path, mapping):
    mp = tmp_path / "mapping.yaml"
    mp.write_text(yaml.safe_dump(mapping))
    return MappedFmuFactory.from_files(fmu_path, mp, building, tmp_path)


def test_mapped_fmu_runs_like_the_native_twin(tmp_path, building, twin_fmu):
    factory = _factory(tmp_path, building, twin_fmu.fmu_path, full_mapping(building))
    mapped = factory(building, EngineOptions())
    native = FmuTwinEngine(twin_fmu, building, EngineOptions(sensor_noise_sigma_k=0.0))
    nb = len(building.building_idx)
    row = BoundaryRow(2.0, 8.0, -250.0, 40.0, 0.6, np.array([-30.0, -21.0]),
                      np.full(building.n_zones, 120.0))
    cmd = Command(np.full(nb, 300.0), np.full(building.n_zones, -30.0), 30.0, 120.0)  # clipped
    try:
        for _ in range(10):
            mapped.step(row, cmd, 1800.0)
            native.step(row, cmd, 1800.0)
        # the mapped FMU's own sensor noise is the description's; compare the air nodes
        a, b = mapped.outputs(), native.outputs()
        np.testing.assert_allclose(a.theta_air_node_degc, b.theta_air_node_degc, atol=1e-12)
        assert a.e_bat_kwh == pytest.approx(b.e_bat_kwh, abs=1e-12)
        np.testing.assert_allclose(a.delivered.q_heat_kw, b.delivered.q_heat_kw, atol=1e-12)
        blob = mapped.get_state()
        mapped.step(row, cmd, 1800.0)
        t1 = mapped.outputs().theta_air_node_degc
        mapped.set_state(blob)
        mapped.step(row, cmd, 1800.0)
        np.testing.assert_array_equal(mapped.outputs().theta_air_node_degc, t1)
    finally:
        mapped.close()
        native.close()


def test_unit_conversion_kelvin(tmp_path, building, twin_fmu):
    """A mapping may say K where the FMU is in K; here the FMU says degC, so K is refused."""
    mapping = full_mapping(building)
    z = building.zone_names[0]
    mapping["outputs"][f"theta_degc[{z}]"]["unit"] = "K"
    with pytest.raises(InvalidInput, match=r"units contradict.*theta_air_node_degc\[office_north\].*'degC'.*'K'"):
        _factory(tmp_path, building, twin_fmu.fmu_path, mapping)


def test_missing_variable_is_named(tmp_path, building, twin_fmu):
    mapping = full_mapping(building)
    mapping["boundary"]["theta_air_degc"]["variable"] = "T_ambient"
    with pytest.raises(InvalidInput, match="has no variable 'T_ambient'"):
        _factory(tmp_path, building, twin_fmu.fmu_path, mapping)


def test_missing_required_output_is_named(tmp_path, building, twin_fmu):
    mapping = full_mapping(building)
    del mapping["outputs"][f"theta_degc[{building.zone_names[-1]}]"]
    with pytest.raises(InvalidInput, match=building.zone_names[-1]):
        _factory(tmp_path, building, twin_fmu.fmu_path, mapping)


def test_no_binary_for_this_platform(tmp_path, building, twin_fmu):
    foreign = tmp_path / "windows_only.fmu"
    with zipfile.ZipFile(twin_fmu.fmu_path) as src, zipfile.ZipFile(foreign, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            name = item.filename.replace("binaries/linux64/", "binaries/win64/").replace(".so", ".dll")
            dst.writestr(name, data)
    with pytest.raises(InvalidInput, match=r"no binary for this platform \(linux64.*win64"):
        _factory(tmp_path, building, foreign, full_mapping(building))


def test_service_refuses_a_bad_user_fmu_at_start(tmp_path, building, twin_fmu):
    from services.twin.app import create_app
    from services.twin.settings import TwinSettings

    mapping = full_mapping(building)
    mapping["inputs"]["p_chp_kw"]["variable"] = "P_CHP"
    mp = tmp_path / "bad.yaml"
    mp.write_text(yaml.safe_dump(mapping))
    with pytest.raises(InvalidInput, match="P_CHP"):   # while the app is wired, before serving
        create_app(TwinSettings(data_dir=tmp_path, twin_fmu_path=twin_fmu.fmu_path,
                                twin_fmu_mapping_file=mp))
