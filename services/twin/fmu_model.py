"""The C twin FMU (DESIGN §3): variable layout, modelDescription.xml, .fmu assembly, engine.

The shared library is built by the package build (``setup.py``) into
``services/twin/fmu/resems_twin.so``. At run time :func:`assemble_fmu` writes a
modelDescription.xml for a building description (its zones, couplings and parameters as FMU
variables with the description's values as start values), zips it with the library into a
``.fmu`` in a cache directory and extracts it for fmpy. :class:`FmuTwinEngine` steps one FMU
instance with fmpy and implements the :class:`~services.twin.engine.TwinEngine` port.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import re
import shutil
import threading
import uuid
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np

from services.twin.engine import (
    BoundaryRow,
    Command,
    DeliveredValues,
    EngineOptions,
    EngineOutputs,
)
from shared.building import Building
from shared.errors import InvalidInput, Unavailable

log = logging.getLogger("resems.twin")

MODEL_IDENTIFIER = "resems_twin"
PLATFORM = "linux64"
LAYOUT_HEADER = "twin_layout.h"
FMI_HEADER_TYPES = {"int": "Integer", "bool": "Boolean"}

# fmpy changes the process's working directory while it loads a shared library; every FMU
# instantiation in this process goes through this lock so two never interleave.
INSTANTIATE_LOCK = threading.Lock()


# --- the variable layout, parsed from the C header ------------------------------------------


@dataclass(frozen=True)
class VarSpec:
    cname: str
    vr: int          # value reference, or field offset for per-zone variables
    name: str
    unit: str
    description: str


@dataclass(frozen=True)
class Layout:
    max_zones: int
    zone_base: int
    zone_stride: int
    beta_base: int
    global_params: tuple[VarSpec, ...]
    global_inputs: tuple[VarSpec, ...]
    global_outputs: tuple[VarSpec, ...]
    zone_params: tuple[VarSpec, ...]
    zone_inputs: tuple[VarSpec, ...]
    zone_outputs: tuple[VarSpec, ...]
    int_params: tuple[VarSpec, ...]
    bool_params: tuple[VarSpec, ...]
    is_server_name: str

    def zone_vr(self, zone: int, spec: VarSpec) -> int:
        return self.zone_base + zone * self.zone_stride + spec.vr

    def beta_vr(self, i: int, j: int) -> int:
        return self.beta_base + i * self.max_zones + j


_ENTRY = re.compile(r'X\((\w+),\s*(\d+),\s*"([^"]*)",\s*"([^"]*)",\s*"([^"]*)"\)')


def fmu_source_dir() -> Path:
    """The package directory holding the FMU's C source, header and built library."""
    return Path(str(resources.files("services.twin").joinpath("fmu")))


def parse_layout(header_text: str) -> Layout:
    """Read the X-macro variable lists and layout constants of ``twin_layout.h``."""

    def constant(name: str) -> int:
        m = re.search(rf"#define\s+{name}\s+(\d+)", header_text)
        if m is None:
            raise ValueError(f"{LAYOUT_HEADER} lacks {name}")
        return int(m.group(1))

    def block(macro: str) -> tuple[VarSpec, ...]:
        m = re.search(rf"#define\s+{macro}\(X\)(.*?)(?:\n\s*\n|\n/\*|\n#)", header_text, re.S)
        if m is None:
            raise ValueError(f"{LAYOUT_HEADER} lacks {macro}")
        specs = tuple(
            VarSpec(c, int(vr), name, unit, desc) for c, vr, name, unit, desc in _ENTRY.findall(m.group(1))
        )
        if not specs:
            raise ValueError(f"{macro} in {LAYOUT_HEADER} has no entries")
        return specs

    is_server = re.search(r'#define\s+TWIN_ZONE_BOOL_IS_SERVER_NAME\s+"(\w+)"', header_text)
    return Layout(
        max_zones=constant("TWIN_MAX_ZONES"),
        zone_base=constant("TWIN_VR_ZONE_BASE"),
        zone_stride=constant("TWIN_VR_ZONE_STRIDE"),
        beta_base=constant("TWIN_VR_BETA_BASE"),
        global_params=block("TWIN_GLOBAL_PARAMS"),
        global_inputs=block("TWIN_GLOBAL_INPUTS"),
        global_outputs=block("TWIN_GLOBAL_OUTPUTS"),
        zone_params=block("TWIN_ZONE_PARAMS"),
        zone_inputs=block("TWIN_ZONE_INPUTS"),
        zone_outputs=block("TWIN_ZONE_OUTPUTS"),
        int_params=block("TWIN_INT_PARAMS"),
        bool_params=block("TWIN_BOOL_PARAMS"),
        is_server_name=is_server.group(1) if is_server else "is_server",
    )


@cache
def layout() -> Layout:
    return parse_layout((fmu_source_dir() / LAYOUT_HEADER).read_text())


def binary_path() -> Path:
    """The FMU's shared library as built by ``pip install`` (setup.py)."""
    path = fmu_source_dir() / f"{MODEL_IDENTIFIER}.so"
    if not path.is_file():
        raise Unavailable(
            f"the twin FMU library {path} is missing; build it with `pip install -e .` "
            "(setup.py compiles services/twin/fmu/resems_twin.c)"
        )
    sources = [fmu_source_dir() / n for n in (f"{MODEL_IDENTIFIER}.c", LAYOUT_HEADER)]
    newest = max((p.stat().st_mtime for p in sources if p.is_file()), default=0.0)
    if newest > path.stat().st_mtime:
        log.warning("the twin FMU library %s is older than its C source; rebuild it with "
                    "`pip install --no-build-isolation -e .`", path)
    return path


# --- parameters from the building description -----------------------------------------------


def zone_var_name(spec_name: str, zone_name: str) -> str:
    return f"{spec_name}[{zone_name}]"


def beta_var_name(a: str, b: str) -> str:
    return f"beta_kw_per_k[{a},{b}]"


@dataclass(frozen=True)
class Parameters:
    """FMU parameter values keyed by FMU variable name (Real, Integer, Boolean)."""

    real: dict[str, float]
    integer: dict[str, int]
    boolean: dict[str, bool]


def fmu_parameters(building: Building, options: EngineOptions) -> Parameters:
    """The twin's parameters for a building description and engine options (DESIGN §3)."""
    tw, pl, fx = building.twin, building.plant, options.effects
    theta0 = (
        list(options.theta_start_degc)
        if options.theta_start_degc is not None
        else building.initial_state.theta_degc
    )
    if len(theta0) != building.n_zones:
        raise InvalidInput(f"theta_start_degc needs {building.n_zones} values, got {len(theta0)}")
    e0 = building.initial_state.e_bat_kwh if options.e_bat_start_kwh is None else options.e_bat_start_kwh
    real: dict[str, float] = {
        "air_mass_time_constant_h": tw.air_mass_time_constant_h,
        "h_air_share_on_air_node": tw.h_air_share_on_air_node,
        "plug_heat_fraction": tw.plug_heat_fraction if fx.plug_heat else 0.0,
        "person_sensible_kw": tw.person_sensible_kw if fx.occupants else 0.0,
        "ventilation_factor": tw.ventilation_factor if fx.ventilation else 0.0,
        "window_g_value": tw.window_g_value if fx.sun else 0.0,
        "sun_share_on_air_node": tw.sun_share_on_air_node,
        "hvac_share_on_air_node": tw.hvac_share_on_air_node,
        "sensor_noise_sigma_k": options.sensor_noise_sigma_k,
        "max_internal_step_s": tw.max_internal_step_s,
        "c_cur": pl.c_cur,
        "eer_cooling": pl.eer_cooling,
        "p_chp_max_kw": pl.p_chp_max_kw,
        "q_rad_max_kw": pl.q_rad_max_kw,
        "q_dump_max_kw": pl.heat_dump_max_kw,
        "p_bat_max_kw": pl.p_bat_max_kw,
        "e_bat_min_kwh": pl.e_bat_min_kwh,
        "e_bat_max_kwh": pl.e_bat_max_kwh,
        "eta_bat_charge": pl.eta_bat_charge if fx.battery_losses else 1.0,
        "eta_bat_discharge": pl.eta_bat_discharge if fx.battery_losses else 1.0,
        "e_bat_start_kwh": e0,
        "theta_set_degc": building.ocp.theta_set_degc,
        "theta_ground_mean_degc": building.ocp.theta_ground_mean_degc,
    }
    boolean: dict[str, bool] = {
        "mass_node_enabled": fx.mass_node,
        "ground_seasonal": fx.ground_seasonal,
        "server_heat_metered": fx.server_heat_metered,
    }
    for i, z in enumerate(building.zones):
        values = {
            "c_th_kwh_per_k": z.c_th_kwh_per_k,
            "air_fraction": z.air_fraction,
            "h_air_kw_per_k": z.h_air_kw_per_k,
            "h_ground_kw_per_k": z.h_ground_kw_per_k,
            "q_heat_max_kw": z.q_heat_max_kw,
            "q_cool_max_kw": z.q_cool_max_kw,
            "floor_m2": z.floor_m2,
            "windows_m2": z.windows_m2,
            "persons_per_m2": z.persons_per_m2,
            "server_mean_kw": z.server_mean_kw,
            "theta_start_degc": float(theta0[i]),
        }
        for name, value in values.items():
            real[zone_var_name(name, z.name)] = float(value)
        boolean[zone_var_name(layout().is_server_name, z.name)] = z.kind == "server"
    beta = building.beta_matrix_kw_per_k
    names = building.zone_names
    for i in range(building.n_zones):
        for j in range(i + 1, building.n_zones):
            real[beta_var_name(names[i], names[j])] = float(beta[i, j])
    integer = {"n_zones": building.n_zones, "noise_seed": int(options.seed) % (2**31)}
    missing = {s.name for s in layout().global_params} - set(real)
    if missing:  # the header gained a parameter this function does not fill
        raise RuntimeError(f"no value for FMU parameters {sorted(missing)}")
    return Parameters(real=real, integer=integer, boolean=boolean)


# --- modelDescription.xml ----------------------------------------------------------------------

UNIT_DEFINITIONS: dict[str, dict[str, str]] = {
    "1": {},
    "h": {"s": "1", "factor": "3600"},
    "s": {"s": "1"},
    "K": {"K": "1"},
    "degC": {"K": "1", "offset": "273.15"},
    "kW": {"kg": "1", "m": "2", "s": "-3", "factor": "1000"},
    "kWh": {"kg": "1", "m": "2", "s": "-2", "factor": "3600000"},
    "kW/K": {"kg": "1", "m": "2", "s": "-3", "K": "-1", "factor": "1000"},
    "kWh/K": {"kg": "1", "m": "2", "s": "-2", "K": "-1", "factor": "3600000"},
    "m2": {"m": "2"},
    "1/m2": {"m": "-2"},
    "W/m2": {"kg": "1", "s": "-3"},
}


@dataclass(frozen=True)
class FmuVariable:
    name: str
    vr: int
    type: str            # Real, Integer, Boolean
    causality: str       # parameter, input, output
    unit: str
    description: str
    start: float | int | bool | None


def fmu_variables(building: Building) -> list[FmuVariable]:
    """Every variable of the twin FMU for this building, in modelDescription order."""
    lay = layout()
    if building.n_zones > lay.max_zones:
        raise InvalidInput(
            f"the twin FMU supports at most {lay.max_zones} zones; the building has {building.n_zones}"
        )
    params = fmu_parameters(building, EngineOptions(sensor_noise_sigma_k=building.twin.sensor_noise_sigma_k))
    out: list[FmuVariable] = []
    for s in lay.int_params:
        out.append(FmuVariable(s.name, s.vr, "Integer", "parameter", "", s.description, params.integer[s.name]))
    for s in lay.bool_params:
        out.append(FmuVariable(s.name, s.vr, "Boolean", "parameter", "", s.description, params.boolean[s.name]))
    for s in lay.global_params:
        out.append(FmuVariable(s.name, s.vr, "Real", "parameter", s.unit, s.description, params.real[s.name]))
    zones = building.zones
    for i, z in enumerate(zones):
        n = zone_var_name(lay.is_server_name, z.name)
        out.append(FmuVariable(n, lay.zone_base + i, "Boolean", "parameter", "", "the zone is a server room",
                               params.boolean[n]))
        for s in lay.zone_params:
            n = zone_var_name(s.name, z.name)
            out.append(FmuVariable(n, lay.zone_vr(i, s), "Real", "parameter", s.unit, s.description,
                                   params.real[n]))
    for i in range(len(zones)):
        for j in range(i + 1, len(zones)):
            n = beta_var_name(zones[i].name, zones[j].name)
            out.append(FmuVariable(n, lay.beta_vr(i, j), "Real", "parameter", "kW/K",
                                   "conductance between the air nodes of two zones", params.real[n]))
    for s in lay.global_inputs:
        out.append(FmuVariable(s.name, s.vr, "Real", "input", s.unit, s.description, 0.0))
    for i, z in enumerate(zones):
        for s in lay.zone_inputs:
            if s.name == "q_heat_kw" and z.kind == "server":
                continue
            if s.name == "p_server_kw" and z.kind != "server":
                continue
            out.append(FmuVariable(zone_var_name(s.name, z.name), lay.zone_vr(i, s), "Real", "input",
                                   s.unit, s.description, 0.0))
    for s in lay.global_outputs:
        out.append(FmuVariable(s.name, s.vr, "Real", "output", s.unit, s.description, None))
    for i, z in enumerate(zones):
        for s in lay.zone_outputs:
            out.append(FmuVariable(zone_var_name(s.name, z.name), lay.zone_vr(i, s), "Real", "output",
                                   s.unit, s.description, None))
    return out


def _fmt(value: float | int | bool) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    return repr(float(value))


def start_values_text(building: Building) -> str:
    """resources/start_values.txt: the parameters' start values, applied by fmi2Instantiate."""
    code = {"Real": "R", "Integer": "I", "Boolean": "B"}
    lines = []
    for v in fmu_variables(building):
        if v.causality == "parameter" and v.start is not None:
            value = float(v.start)
            lines.append(f"{code[v.type]} {v.vr} {value!r}")
    return "\n".join(lines) + "\n"


def model_description_xml(building: Building) -> str:
    """modelDescription.xml (FMI 2.0 co-simulation) of the twin for a building description."""
    variables = fmu_variables(building)
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0",
        "modelName": "resEMS digital twin",
        "guid": "{00000000-0000-0000-0000-000000000000}",
        "description": f"resEMS twin of building {building.name} {building.version} "
                       f"(description {building.fingerprint()}), DESIGN.md section 3",
        "generationTool": "resEMS services.twin.fmu_model",
        "variableNamingConvention": "flat",
        "numberOfEventIndicators": "0",
    })
    ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": MODEL_IDENTIFIER,
        "canHandleVariableCommunicationStepSize": "true",
        "canGetAndSetFMUstate": "true",
        "canSerializeFMUstate": "true",
        "canNotUseMemoryManagementFunctions": "true",
    })
    units = ET.SubElement(root, "UnitDefinitions")
    used = {v.unit for v in variables if v.unit}
    for name in sorted(used):
        unit = ET.SubElement(units, "Unit", {"name": name})
        ET.SubElement(unit, "BaseUnit", UNIT_DEFINITIONS[name])
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0", "stepSize": str(building.ocp.ts_s)})
    mv = ET.SubElement(root, "ModelVariables")
    outputs: list[int] = []
    for index, v in enumerate(variables, start=1):
        attrs = {"name": v.name, "valueReference": str(v.vr), "description": v.description,
                 "causality": v.causality}
        if v.causality == "parameter":
            attrs["variability"] = "fixed"
        elif v.type == "Real":
            attrs["variability"] = "continuous"
        sv = ET.SubElement(mv, "ScalarVariable", attrs)
        type_attrs = {}
        if v.unit:
            type_attrs["unit"] = v.unit
        if v.start is not None:
            type_attrs["start"] = _fmt(v.start)
        ET.SubElement(sv, v.type, type_attrs)
        if v.causality == "output":
            outputs.append(index)
    ms = ET.SubElement(root, "ModelStructure")
    out_el = ET.SubElement(ms, "Outputs")
    init_el = ET.SubElement(ms, "InitialUnknowns")
    for index in outputs:
        ET.SubElement(out_el, "Unknown", {"index": str(index)})
        ET.SubElement(init_el, "Unknown", {"index": str(index)})
    ET.indent(root)
    body = ET.tostring(root, encoding="unicode")
    guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, hashlib.sha256(body.encode()).hexdigest())) + "}"
    body = body.replace("{00000000-0000-0000-0000-000000000000}", guid, 1)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + body + "\n"


# --- assembly -----------------------------------------------------------------------------


@dataclass(frozen=True)
class AssembledFmu:
    fmu_path: Path
    unzip_dir: Path
    guid: str
    model_identifier: str = MODEL_IDENTIFIER


def assemble_fmu(building: Building, cache_dir: Path) -> AssembledFmu:
    """Zip modelDescription.xml and the built library into ``cache_dir/<key>/resems_twin.fmu``.

    The key hashes the library and the description, so a rebuilt library or a changed building
    gives a new FMU and an unchanged one is reused. The FMU is also extracted for fmpy.
    """
    from fmpy import read_model_description

    xml = model_description_xml(building)
    starts = start_values_text(building)
    lib = binary_path().read_bytes()
    key = hashlib.sha256(lib + xml.encode() + starts.encode()).hexdigest()[:16]
    target = Path(cache_dir) / key
    fmu_path = target / f"{MODEL_IDENTIFIER}.fmu"
    unzip_dir = target / "unzipped"
    if not (fmu_path.is_file() and (unzip_dir / "modelDescription.xml").is_file()):
        tmp = Path(cache_dir) / f".{key}.{uuid.uuid4().hex}"
        (tmp / "unzipped" / "binaries" / PLATFORM).mkdir(parents=True)
        (tmp / "unzipped" / "resources").mkdir()
        (tmp / "unzipped" / "resources" / "start_values.txt").write_text(starts)
        with zipfile.ZipFile(tmp / fmu_path.name, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("modelDescription.xml", xml)
            zf.writestr(f"binaries/{PLATFORM}/{MODEL_IDENTIFIER}.so", lib)
            zf.writestr("resources/start_values.txt", starts)
            zf.writestr("documentation/index.html",
                        "<html><body>resEMS digital twin, see DESIGN.md section 3.</body></html>")
        (tmp / "unzipped" / "modelDescription.xml").write_text(xml)
        (tmp / "unzipped" / "binaries" / PLATFORM / f"{MODEL_IDENTIFIER}.so").write_bytes(lib)
        try:
            tmp.rename(target)
        except OSError:  # another process assembled the same FMU first
            shutil.rmtree(tmp, ignore_errors=True)
    md = read_model_description(str(unzip_dir))
    return AssembledFmu(fmu_path=fmu_path, unzip_dir=unzip_dir, guid=md.guid)


# --- the engine -----------------------------------------------------------------------------


class FmuTwinEngine:
    """One instance of the C twin FMU, stepped by fmpy (implements ``TwinEngine``)."""

    kind = "fmu"

    def __init__(self, fmu: AssembledFmu, building: Building, options: EngineOptions,
                 instance_name: str = "twin") -> None:
        from fmpy.fmi2 import FMU2Slave

        lay = layout()
        self.building = building
        self._time_s = 0.0
        self._stepped = False
        names = building.zone_names
        zi = {s.name: s for s in lay.zone_inputs}
        zo = {s.name: s for s in lay.zone_outputs}
        gi = {s.name: s.vr for s in lay.global_inputs}
        go = {s.name: s.vr for s in lay.global_outputs}
        b_idx, s_idx = list(building.building_idx), list(building.server_idx)
        self._vr_in_global = [gi[n] for n in ("theta_air_degc", "theta_ground_degc", "p_dem_kw",
                                                "p_pv_kw", "occupancy", "p_bat_kw", "p_chp_kw")]
        self._vr_q_heat = [lay.zone_vr(i, zi["q_heat_kw"]) for i in b_idx]
        self._vr_q_cool = [lay.zone_vr(i, zi["q_cool_kw"]) for i in range(len(names))]
        self._vr_irr = [lay.zone_vr(i, zi["irr_facade_w_m2"]) for i in range(len(names))]
        self._vr_server = [lay.zone_vr(i, zi["p_server_kw"]) for i in s_idx]
        self._zone_out = {name: [lay.zone_vr(i, spec) for i in range(len(names))] for name, spec in zo.items()}
        self._global_out = go
        self._b_idx = b_idx
        params = fmu_parameters(building, options)
        by_name = {v.name: v for v in fmu_variables(building)}
        with INSTANTIATE_LOCK:
            self._fmu = FMU2Slave(guid=fmu.guid, unzipDirectory=str(fmu.unzip_dir),
                                  modelIdentifier=fmu.model_identifier, instanceName=instance_name)
            self._fmu.instantiate()
        try:
            self._fmu.setupExperiment(startTime=0.0)
            self._fmu.setReal([by_name[n].vr for n in params.real], list(params.real.values()))
            self._fmu.setInteger([by_name[n].vr for n in params.integer], list(params.integer.values()))
            self._fmu.setBoolean([by_name[n].vr for n in params.boolean], list(params.boolean.values()))
            self._fmu.enterInitializationMode()
            self._fmu.exitInitializationMode()
        except Exception:
            self.close()
            raise

    def step(self, boundary: BoundaryRow, command: Command, dt_s: float) -> None:
        fmu = self._fmu
        fmu.setReal(self._vr_in_global, [boundary.theta_air_degc, boundary.theta_ground_degc,
                                         boundary.p_dem_kw, boundary.p_pv_kw, boundary.occupancy,
                                         float(command.p_bat_kw), float(command.p_chp_kw)])
        fmu.setReal(self._vr_q_heat + self._vr_q_cool + self._vr_irr + self._vr_server,
                    [*map(float, command.q_heat_kw), *map(float, command.q_cool_kw),
                     *map(float, boundary.irr_facade_w_m2), *map(float, boundary.p_server_kw)])
        fmu.doStep(currentCommunicationPoint=self._time_s, communicationStepSize=float(dt_s))
        self._time_s += float(dt_s)
        self._stepped = True

    def _zone(self, name: str) -> np.ndarray:
        return np.array(self._fmu.getReal(self._zone_out[name]))

    def outputs(self) -> EngineOutputs:
        g = dict(zip(self._global_out, self._fmu.getReal(list(self._global_out.values())), strict=True))
        delivered = None
        if self._stepped:
            delivered = DeliveredValues(
                q_heat_kw=self._zone("q_heat_delivered_kw")[self._b_idx],
                q_cool_kw=self._zone("q_cool_delivered_kw"),
                p_bat_kw=g["p_bat_delivered_kw"], p_chp_kw=g["p_chp_delivered_kw"],
                q_rad_kw=g["q_rad_kw"], p_grid_kw=g["p_grid_kw"],
            )
        gains = {k: g[k] for k in ("q_plug_total_kw", "q_occupants_total_kw", "q_sun_total_kw",
                                   "q_ground_total_kw", "q_server_total_kw", "q_chp_kw", "q_dump_kw",
                                   "q_heat_total_kw", "q_cool_total_kw")}
        return EngineOutputs(
            theta_degc=self._zone("theta_degc"), e_bat_kwh=g["e_bat_kwh"], delivered=delivered,
            theta_air_node_degc=self._zone("theta_air_node_degc"),
            theta_mass_degc=self._zone("theta_mass_degc"), gains_kw=gains,
        )

    def get_state(self) -> bytes:
        state = self._fmu.getFMUstate()
        try:
            blob = self._fmu.serializeFMUstate(state)
        finally:
            self._fmu.freeFMUstate(state)
        return _pack_time(self._time_s, self._stepped) + blob

    def set_state(self, blob: bytes) -> None:
        time_s, stepped, fmu_blob = _unpack_time(blob)
        try:
            state = self._fmu.deSerializeFMUstate(fmu_blob)
        except Exception as exc:  # fmpy raises FMICallException on fmi2Error
            raise InvalidInput(f"the snapshot's FMU state is not valid for this twin: {exc}") from exc
        try:
            self._fmu.setFMUstate(state)
        finally:
            self._fmu.freeFMUstate(state)
        self._time_s, self._stepped = time_s, stepped

    def close(self) -> None:
        fmu, self._fmu = getattr(self, "_fmu", None), None
        if fmu is not None:
            # terminating an instance whose initialization failed may fail too
            with contextlib.suppress(Exception):
                fmu.terminate()
            fmu.freeInstance()


_TIME_HEADER = b"RTW1"


def _pack_time(time_s: float, stepped: bool) -> bytes:
    return _TIME_HEADER + np.array([time_s, float(stepped)], "<f8").tobytes()


def _unpack_time(blob: bytes) -> tuple[float, bool, bytes]:
    if len(blob) < 20 or blob[:4] != _TIME_HEADER:
        raise InvalidInput("the snapshot's FMU state does not come from the resEMS twin FMU")
    t, stepped = np.frombuffer(blob[4:20], "<f8")
    return float(t), bool(stepped), blob[20:]


class FmuEngineFactory:
    """Builds :class:`FmuTwinEngine` instances; assembles the FMU once per building."""

    def __init__(self, cache_dir: Path) -> None:
        self.cache_dir = Path(cache_dir)
        self._assembled: dict[str, AssembledFmu] = {}
        self._lock = threading.Lock()
        self._count = 0

    def fmu_for(self, building: Building) -> AssembledFmu:
        key = building.fingerprint()
        with self._lock:
            if key not in self._assembled:
                self.cache_dir.mkdir(parents=True, exist_ok=True)
                self._assembled[key] = assemble_fmu(building, self.cache_dir)
            return self._assembled[key]

    def __call__(self, building: Building, options: EngineOptions) -> FmuTwinEngine:
        fmu = self.fmu_for(building)
        with self._lock:
            self._count += 1
            name = f"twin{self._count}"
        return FmuTwinEngine(fmu, building, options, instance_name=name)


def main(argv: list[str] | None = None) -> int:
    """Write the twin FMU for a building description, e.g. to load it in another FMI tool.

    ``python -m services.twin.fmu_model OUT.fmu [--building FILE]``
    """
    import argparse

    from shared.building import load_building

    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0] if main.__doc__ else None)
    ap.add_argument("out", type=Path)
    ap.add_argument("--building", type=Path, default=None)
    args = ap.parse_args(argv)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        fmu = assemble_fmu(load_building(args.building), Path(tmp))
        shutil.copyfile(fmu.fmu_path, args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
