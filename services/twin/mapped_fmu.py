"""Any FMU behind the gateway: a user-supplied FMU through a YAML variable mapping (DESIGN §3).

Mapping file (gateway point → FMU variable, with the unit the FMU variable is in)::

    parameters:            # optional: FMU parameter start values to override
      someParameter: 1.5
    boundary:              # optional: data-set signals fed to the FMU
      theta_air_degc: {variable: TAmb, unit: K}
      irr_facade_w_m2[office_south]: {variable: irrSouth, unit: W/m2}
    inputs:                # set-points (q_heat_kw[<zone>], q_cool_kw[<zone>], p_bat_kw, p_chp_kw)
      q_heat_kw[office_north]: {variable: Q_flow_heat_1, unit: W}
    outputs:               # theta_degc[<zone>] for every zone is required; e_bat_kwh optional
      theta_degc[office_north]: {variable: T_zone_1, unit: K}

Set-points are clipped to the plant limits before they reach the FMU, and the delivered
values are those clipped values. When the FMU has no battery output (``e_bat_kwh`` unmapped),
the battery follows :mod:`services.twin.plant`. The FMU is refused — with a message naming the
problem — when it has no binary for this platform, lacks a mapped variable, or declares a
unit that contradicts the mapping.
"""

from __future__ import annotations

import contextlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from services.twin.engine import BoundaryRow, Command, EngineOptions, EngineOutputs
from services.twin.fmu_model import INSTANTIATE_LOCK, PLATFORM
from services.twin.plant import actuate, battery_step, delivered
from shared.building import Building
from shared.errors import InvalidInput

# gateway unit → {FMU unit: (scale, offset)}: fmu_value = gateway_value · scale + offset
UNIT_CONVERSIONS: dict[str, dict[str, tuple[float, float]]] = {
    "degC": {"degC": (1.0, 0.0), "K": (1.0, 273.15)},
    "kW": {"kW": (1.0, 0.0), "W": (1000.0, 0.0)},
    "kWh": {"kWh": (1.0, 0.0), "Wh": (1000.0, 0.0), "J": (3.6e6, 0.0)},
    "W/m2": {"W/m2": (1.0, 0.0)},
    "1": {"1": (1.0, 0.0)},
}


class _Entry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    variable: str
    unit: str


class Mapping(BaseModel):
    model_config = ConfigDict(extra="forbid")
    parameters: dict[str, float] = Field(default_factory=dict)
    boundary: dict[str, _Entry] = Field(default_factory=dict)
    inputs: dict[str, _Entry] = Field(default_factory=dict)
    outputs: dict[str, _Entry] = Field(default_factory=dict)


def gateway_units(building: Building) -> dict[str, dict[str, str]]:
    """Points a mapping may name, per section, with their gateway unit."""
    names = building.zone_names
    b_names = [names[i] for i in building.building_idx]
    s_names = [names[i] for i in building.server_idx]
    boundary = {"theta_air_degc": "degC", "theta_ground_degc": "degC", "p_dem_kw": "kW",
                "p_pv_kw": "kW", "occupancy": "1"}
    boundary |= {f"p_server_kw[{z}]": "kW" for z in s_names}
    boundary |= {f"irr_facade_w_m2[{z}]": "W/m2" for z in names}
    inputs = {f"q_heat_kw[{z}]": "kW" for z in b_names} | {f"q_cool_kw[{z}]": "kW" for z in names}
    inputs |= {"p_bat_kw": "kW", "p_chp_kw": "kW"}
    outputs = {f"theta_degc[{z}]": "degC" for z in names} | {"e_bat_kwh": "kWh"}
    return {"boundary": boundary, "inputs": inputs, "outputs": outputs}


@dataclass(frozen=True)
class Channel:
    point: str
    vr: int
    scale: float
    offset: float


@dataclass(frozen=True)
class CheckedFmu:
    unzip_dir: Path
    guid: str
    model_identifier: str
    can_serialize: bool
    parameters: dict[int, float]
    boundary: dict[str, Channel]
    inputs: dict[str, Channel]
    outputs: dict[str, Channel]


def load_mapping(path: Path) -> Mapping:
    try:
        data = yaml.safe_load(Path(path).read_text())
        return Mapping.model_validate(data or {})
    except (OSError, yaml.YAMLError, ValidationError) as exc:
        raise InvalidInput(f"mapping file {path}: {exc}", field="mapping") from exc


def check_fmu(fmu_path: Path, mapping: Mapping, building: Building, extract_dir: Path) -> CheckedFmu:
    """Validate a user FMU against a mapping; extract it. Raises InvalidInput naming the problem."""
    from fmpy import read_model_description

    fmu_path = Path(fmu_path)
    try:
        md = read_model_description(str(fmu_path))
    except Exception as exc:  # fmpy raises plain exceptions for bad FMUs
        raise InvalidInput(f"{fmu_path.name}: not a readable FMU ({exc})", field="fmu") from exc
    if md.coSimulation is None:
        raise InvalidInput(f"{fmu_path.name} is not a co-simulation FMU", field="fmu")
    ident = md.coSimulation.modelIdentifier
    with zipfile.ZipFile(fmu_path) as zf:
        names = zf.namelist()
        binary = f"binaries/{PLATFORM}/{ident}.so"
        if binary not in names:
            found = sorted({n.split("/")[1] for n in names if n.startswith("binaries/") and n.count("/") >= 2})
            raise InvalidInput(f"{fmu_path.name} has no binary for this platform ({PLATFORM}: "
                               f"{binary} is missing; platforms in the FMU: {found or 'none'})",
                               field="fmu", platform=PLATFORM)
        target = Path(extract_dir) / f"{ident}-{md.guid.strip('{}')}"
        if not (target / binary).is_file():
            zf.extractall(target)
    variables = {v.name: v for v in md.modelVariables}
    allowed = gateway_units(building)
    missing_outputs = [p for p in allowed["outputs"] if p.startswith("theta_degc[") and p not in mapping.outputs]
    if missing_outputs:
        raise InvalidInput(f"the mapping lacks the required outputs {missing_outputs}", field="mapping")

    def channels(section: str, entries: dict[str, _Entry]) -> dict[str, Channel]:
        out = {}
        for point, entry in entries.items():
            if point not in allowed[section]:
                raise InvalidInput(f"mapping {section}: {point!r} is not a gateway point "
                                   f"(known: {sorted(allowed[section])})", field="mapping", point=point)
            var = variables.get(entry.variable)
            if var is None:
                raise InvalidInput(f"{fmu_path.name} has no variable {entry.variable!r} "
                                   f"(mapped to {point})", field="mapping", point=point,
                                   variable=entry.variable)
            if var.type != "Real":
                raise InvalidInput(f"variable {entry.variable!r} is {var.type}, not Real", point=point)
            gw_unit = allowed[section][point]
            conv = UNIT_CONVERSIONS.get(gw_unit, {}).get(entry.unit)
            if conv is None:
                raise InvalidInput(f"mapping of {point}: unit {entry.unit!r} cannot express "
                                   f"{gw_unit!r}", point=point)
            declared = var.unit or (var.declaredType.unit if var.declaredType is not None else None)
            if declared is not None and declared != entry.unit and not (
                    declared in ("", "1") and entry.unit == "1"):
                raise InvalidInput(f"units contradict: {fmu_path.name} declares {entry.variable!r} "
                                   f"in {declared!r}, the mapping of {point} says {entry.unit!r}",
                                   point=point, variable=entry.variable)
            wanted = {"boundary": "input", "inputs": "input", "outputs": "output"}[section]
            if var.causality != wanted:
                raise InvalidInput(f"variable {entry.variable!r} (mapped to {point}) has causality "
                                   f"{var.causality!r}, the mapping needs {wanted!r}", point=point)
            out[point] = Channel(point, var.valueReference, conv[0], conv[1])
        return out

    params = {}
    for name, value in mapping.parameters.items():
        var = variables.get(name)
        if var is None or var.causality != "parameter" or var.type != "Real":
            raise InvalidInput(f"{fmu_path.name} has no Real parameter {name!r}", field="mapping")
        params[var.valueReference] = float(value)
    return CheckedFmu(unzip_dir=target, guid=md.guid, model_identifier=ident,
                      can_serialize=bool(md.coSimulation.canSerializeFMUstate),
                      parameters=params, boundary=channels("boundary", mapping.boundary),
                      inputs=channels("inputs", mapping.inputs),
                      outputs=channels("outputs", mapping.outputs))


class MappedFmuEngine:
    """A user FMU stepped by fmpy through a checked mapping (implements ``TwinEngine``)."""

    kind = "mapped-fmu"

    def __init__(self, fmu: CheckedFmu, building: Building, options: EngineOptions) -> None:
        from fmpy.fmi2 import FMU2Slave

        self.fmu, self.building, self.options = fmu, building, options
        self._e = float(building.initial_state.e_bat_kwh if options.e_bat_start_kwh is None
                        else options.e_bat_start_kwh)
        self._delivered: dict | None = None
        self._time_s = 0.0
        self._rng = np.random.default_rng(options.seed)
        with INSTANTIATE_LOCK:
            self._slave = FMU2Slave(guid=fmu.guid, unzipDirectory=str(fmu.unzip_dir),
                                    modelIdentifier=fmu.model_identifier, instanceName="mapped")
            self._slave.instantiate()
        self._slave.setupExperiment(startTime=0.0)
        if fmu.parameters:
            self._slave.setReal(list(fmu.parameters), list(fmu.parameters.values()))
        self._slave.enterInitializationMode()
        self._slave.exitInitializationMode()
        self._noise = self._draw()

    def _draw(self) -> np.ndarray:
        s = self.options.sensor_noise_sigma_k
        n = self.building.n_zones
        return s * self._rng.standard_normal(n) if s > 0 else np.zeros(n)

    def _set(self, channels: dict[str, Channel], values: dict[str, float]) -> None:
        vrs, vals = [], []
        for point, ch in channels.items():
            vrs.append(ch.vr)
            vals.append(values[point] * ch.scale + ch.offset)
        if vrs:
            self._slave.setReal(vrs, vals)

    def step(self, boundary: BoundaryRow, command: Command, dt_s: float) -> None:
        b = self.building
        names = b.zone_names
        act = actuate(b, command)
        bvals = {"theta_air_degc": boundary.theta_air_degc,
                 "theta_ground_degc": boundary.theta_ground_degc, "p_dem_kw": boundary.p_dem_kw,
                 "p_pv_kw": boundary.p_pv_kw, "occupancy": boundary.occupancy}
        bvals |= {f"p_server_kw[{names[i]}]": float(v)
                  for i, v in zip(b.server_idx, boundary.p_server_kw, strict=True)}
        bvals |= {f"irr_facade_w_m2[{z}]": float(v)
                  for z, v in zip(names, boundary.irr_facade_w_m2, strict=True)}
        ivals = {f"q_heat_kw[{names[i]}]": float(v)
                 for i, v in zip(b.building_idx, act.q_heat_kw, strict=True)}
        ivals |= {f"q_cool_kw[{z}]": float(v) for z, v in zip(names, act.q_cool_kw, strict=True)}
        p_bat, e_next = battery_step(b, self._e, command.p_bat_kw, dt_s / 3600.0,
                                     b.plant.eta_bat_charge, b.plant.eta_bat_discharge)
        ivals |= {"p_bat_kw": p_bat, "p_chp_kw": act.p_chp_kw}
        self._set(self.fmu.boundary, bvals)
        self._set(self.fmu.inputs, ivals)
        self._slave.doStep(currentCommunicationPoint=self._time_s, communicationStepSize=dt_s)
        self._time_s += dt_s
        self._e = e_next
        if "e_bat_kwh" in self.fmu.outputs:
            self._e = self._read("e_bat_kwh")
        dv = delivered(b, act, p_bat, boundary.p_dem_kw, boundary.p_pv_kw)
        self._delivered = {"q_heat_kw": dv.q_heat_kw.tolist(), "q_cool_kw": dv.q_cool_kw.tolist(),
                           "p_bat_kw": dv.p_bat_kw, "p_chp_kw": dv.p_chp_kw,
                           "q_rad_kw": dv.q_rad_kw, "p_grid_kw": dv.p_grid_kw}
        self._noise = self._draw()

    def _read(self, point: str) -> float:
        ch = self.fmu.outputs[point]
        return (self._slave.getReal([ch.vr])[0] - ch.offset) / ch.scale

    def outputs(self) -> EngineOutputs:
        from services.twin.engine import DeliveredValues

        theta = np.array([self._read(f"theta_degc[{z}]") for z in self.building.zone_names])
        dv = None
        if self._delivered is not None:
            d = self._delivered
            dv = DeliveredValues(np.asarray(d["q_heat_kw"]), np.asarray(d["q_cool_kw"]),
                                 d["p_bat_kw"], d["p_chp_kw"], d["q_rad_kw"], d["p_grid_kw"])
        return EngineOutputs(theta_degc=theta + self._noise, e_bat_kwh=self._e, delivered=dv,
                             theta_air_node_degc=theta)

    def get_state(self) -> bytes:
        if not self.fmu.can_serialize:
            raise InvalidInput("this FMU cannot serialize its state, so it has no snapshots")
        st = self._slave.getFMUstate()
        try:
            blob = self._slave.serializeFMUstate(st)
        finally:
            self._slave.freeFMUstate(st)
        head = json.dumps({"e": self._e, "t": self._time_s, "delivered": self._delivered,
                           "noise": self._noise.tolist(), "rng": self._rng.bit_generator.state})
        return head.encode() + b"\n" + blob

    def set_state(self, blob: bytes) -> None:
        head, _, fmu_blob = blob.partition(b"\n")
        try:
            meta = json.loads(head)
            state = self._slave.deSerializeFMUstate(fmu_blob)
        except Exception as exc:  # fmpy raises FMICallException
            raise InvalidInput(f"the snapshot's state is not valid for this FMU: {exc}") from exc
        self._slave.setFMUstate(state)
        self._slave.freeFMUstate(state)
        self._e, self._time_s, self._delivered = float(meta["e"]), float(meta["t"]), meta["delivered"]
        self._noise = np.asarray(meta["noise"], float)
        self._rng.bit_generator.state = meta["rng"]

    def close(self) -> None:
        slave, self._slave = getattr(self, "_slave", None), None
        if slave is not None:
            with contextlib.suppress(Exception):
                slave.terminate()
            slave.freeInstance()


class MappedFmuFactory:
    def __init__(self, fmu: CheckedFmu) -> None:
        self.fmu = fmu

    @classmethod
    def from_files(cls, fmu_path: Path, mapping_path: Path | None, building: Building,
                   data_dir: Path) -> MappedFmuFactory:
        if mapping_path is None:
            raise InvalidInput("a user FMU needs a mapping file (EMS_TWIN_FMU_MAPPING_FILE)",
                               field="mapping")
        mapping = load_mapping(mapping_path)
        extract = Path(data_dir) / "twin" / "user-fmu"
        extract.mkdir(parents=True, exist_ok=True)
        return cls(check_fmu(fmu_path, mapping, building, extract))

    def __call__(self, building: Building, options: EngineOptions) -> MappedFmuEngine:
        return MappedFmuEngine(self.fmu, building, options)
