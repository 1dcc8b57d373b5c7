"""The building description (DESIGN.md §2.1–2.3, §3): validated pydantic models.

The description lives in ``shared/data/building.yaml``; every service loads it with
:func:`load_building`. Nothing else hard-codes the number of zones: take it from
``building.n_zones`` and the index helpers here.
"""

from __future__ import annotations

import hashlib
import json
from enum import StrEnum
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Self

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    model_serializer,
    model_validator,
)

from shared.errors import InvalidInput, validation_summary

NonNeg = Annotated[float, Field(ge=0)]
Pos = Annotated[float, Field(gt=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ZoneKind(StrEnum):
    building = "building"
    server = "server"


class Site(_Strict):
    latitude_deg: Annotated[float, Field(ge=-90, le=90)]
    longitude_deg: Annotated[float, Field(ge=-180, le=180)]
    altitude_m: float = 0.0
    timezone: str   # IANA name; every local time of the system is in it (no default elsewhere)
    holiday_subdivision: str = "HE"


class Zone(_Strict):
    name: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]*$")]
    kind: ZoneKind
    c_th_kwh_per_k: Pos
    h_air_kw_per_k: NonNeg
    h_ground_kw_per_k: NonNeg
    q_heat_max_kw: NonNeg
    q_cool_max_kw: NonNeg
    floor_m2: NonNeg
    windows_m2: NonNeg
    facade_azimuth_deg: Annotated[float, Field(ge=0, lt=360)] = 180.0
    air_fraction: Annotated[float, Field(gt=0, lt=1)] = 0.2
    persons_per_m2: NonNeg = 0.0
    server_mean_kw: NonNeg = 0.0

    @model_validator(mode="after")
    def _server_rules(self) -> Self:
        if self.kind is ZoneKind.server:
            if self.q_heat_max_kw != 0:
                raise ValueError(f"server zone {self.name!r} has heating (q_heat_max_kw must be 0)")
            if self.h_ground_kw_per_k != 0:
                raise ValueError(f"server zone {self.name!r} has ground contact (must be 0)")
        elif self.server_mean_kw != 0:
            raise ValueError(f"building zone {self.name!r} has a server load")
        return self


class Coupling(_Strict):
    a: str
    b: str
    beta_kw_per_k: Pos


class Plant(_Strict):
    p_chp_max_kw: NonNeg
    c_cur: Pos
    q_rad_max_kw: NonNeg
    q_dump_max_kw: NonNeg | None = Field(
        default=None, description="largest CHP heat the emergency cooler can reject [kW]; "
        "None: all the CHP's heat (p_chp_max_kw / c_cur)")
    eer_cooling: Pos
    eta_boiler: Annotated[float, Field(gt=0, le=1)]
    eta_chp_el: Annotated[float, Field(gt=0, le=1)]
    p_bat_max_kw: NonNeg
    e_bat_min_kwh: NonNeg
    e_bat_max_kwh: NonNeg
    e_bat_capacity_kwh: Pos
    eta_bat_charge: Annotated[float, Field(gt=0, le=1)] = 1.0
    eta_bat_discharge: Annotated[float, Field(gt=0, le=1)] = 1.0
    p_grid_min_kw: float
    p_grid_max_kw: float
    pv_peak_kwp: NonNeg
    pv_tilt_deg: Annotated[float, Field(ge=0, le=90)] = 25.0
    pv_azimuth_deg: Annotated[float, Field(ge=0, lt=360)] = 180.0
    mean_load_kw: Pos
    server_loads_mean_kw: list[NonNeg]

    @property
    def heat_dump_max_kw(self) -> float:
        """The emergency cooler's capacity [kW] (``q_dump_max_kw``, by default the CHP's full
        heat, so that the CHP can always run)."""
        if self.q_dump_max_kw is None:
            return self.p_chp_max_kw / self.c_cur
        return self.q_dump_max_kw

    @model_validator(mode="after")
    def _ranges(self) -> Self:
        if not self.e_bat_min_kwh <= self.e_bat_max_kwh <= self.e_bat_capacity_kwh:
            raise ValueError("need e_bat_min_kwh <= e_bat_max_kwh <= e_bat_capacity_kwh")
        if not self.p_grid_min_kw <= 0 <= self.p_grid_max_kw:
            raise ValueError("need p_grid_min_kw <= 0 <= p_grid_max_kw")
        return self


class Prices(_Strict):
    c_gas_eur_per_kwh: NonNeg
    c_buy_eur_per_kwh: NonNeg
    c_sell_eur_per_kwh: NonNeg
    c_peak_eur_per_kw: NonNeg

    @model_validator(mode="after")
    def _convex(self) -> Self:
        if self.c_sell_eur_per_kwh > self.c_buy_eur_per_kwh:
            raise ValueError("c_sell must not exceed c_buy (the OCP would not be convex)")
        return self


class OcpConfig(_Strict):
    ts_s: Annotated[int, Field(gt=0)] = 1800
    horizon_steps: Annotated[int, Field(gt=0, le=336)] = 48
    theta_set_degc: float = 22.0
    server_band_degc: tuple[float, float] = (15.0, 21.0)
    weight_comfort: NonNeg = 0.99
    weight_server: NonNeg = 1.0
    weight_monetary: NonNeg = 0.01
    theta_ground_mean_degc: float = 11.13
    input_regularization: NonNeg = 1e-5
    """Weight of Σ (P/100 kW)² over every power decision of the horizon in J_opt. It makes the
    optimum unique: equal-cost plans (which zone takes the CHP heat that is cooled away, say)
    would otherwise be chosen by solver round-off. Tolerance: it moves DESIGN's J by less than
    1e-6 relative (≤ 1.6e-7 measured over 12 horizons, docs/architecture.md)."""

    @property
    def ts_h(self) -> float:
        return self.ts_s / 3600.0

    @model_validator(mode="after")
    def _band(self) -> Self:
        lo, hi = self.server_band_degc
        if lo > hi:
            raise ValueError("server_band_degc must be (low, high) with low <= high")
        return self


class TwinConfig(_Strict):
    air_mass_time_constant_h: Pos = 2.0
    h_air_share_on_air_node: Fraction = 0.4
    plug_heat_fraction: Fraction = 0.4
    person_sensible_kw: NonNeg = 0.1
    ventilation_factor: NonNeg = 0.3
    window_g_value: Fraction = 0.5
    sun_share_on_air_node: Fraction = 0.7
    hvac_share_on_air_node: Fraction = 0.2
    ground_depth_m: NonNeg = 1.5
    ground_diffusivity_m2_per_day: Pos = 0.05
    sensor_noise_sigma_k: NonNeg = 0.01
    max_internal_step_s: Annotated[float, Field(gt=0, le=1800)] = 60.0


class InitialState(_Strict):
    theta_degc: list[float]
    e_bat_kwh: NonNeg


class Plausible(_Strict):
    """What a reading can be at the site (DESIGN §7): beyond it a number is not a measurement
    or a prediction of this building. The datastore refuses a record outside, the controller
    a gateway's measurement. Not physics: neither the twin nor the OCP reads it."""

    theta_zone_degc: tuple[float, float] = (-40.0, 70.0)
    """Any zone's air temperature, measured or predicted [°C]."""
    theta_air_degc: tuple[float, float] = (-40.0, 50.0)
    """The ambient air temperature [°C]."""

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        for name in ("theta_zone_degc", "theta_air_degc"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"plausible.{name} must be (low, high) with low < high")
        return self


class Alarms(_Strict):
    """The alarm rules the datastore evaluates on every step batch and trend batch it stores
    (issue 30 item 1; ``services/datastore/alarms.py``). A condition must hold for at least
    its delay before it raises an alarm, and the first record without it clears the alarm."""

    zone_band_k: Pos = 3.0
    """A building zone alarms outside ``ocp.theta_set_degc`` ± this band [K]."""
    zone_delay_s: NonNeg = 3600.0
    """... for at least this long [s] (one hour: a morning's warm-up is no alarm)."""
    server_margin_k: NonNeg = 0.5
    """A server zone alarms outside ``ocp.server_band_degc`` widened by this margin [K]: the
    controller keeps a server zone at its band's edge (the cheapest place), and the
    plant's noise takes it a few tenths beyond every other step — no alarm for that."""
    server_delay_s: NonNeg = 0.0
    """A server zone outside its band (and margin) alarms after this long [s]: at once."""
    point_delay_s: NonNeg = 900.0
    """A field point ``stale`` or ``comm_fail`` in the trend log alarms after this long [s]."""
    degraded_delay_s: NonNeg = 0.0
    """A degraded cycle (any flag but ``solver_failed``) alarms after this long [s]."""
    solver_delay_s: NonNeg = 0.0
    """A failed solve (the flag ``solver_failed``) alarms after this long [s]: at once."""


class Building(_Strict):
    name: str
    version: str
    site: Site
    zones: list[Zone]
    couplings: list[Coupling]
    plant: Plant
    prices: Prices
    ocp: OcpConfig
    twin: TwinConfig = TwinConfig()
    initial_state: InitialState
    plausible: Plausible = Plausible()
    alarms: Alarms = Alarms()
    provenance: dict[str, Any] | None = None
    """Where the parameters came from when they were identified from data (``ems identify``,
    ``services.orchestrator.run.identify``): source and hash of the data, periods, fit statistics, code version.
    None for a hand-written description."""

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        names = [z.name for z in self.zones]
        if len(set(names)) != len(names):
            raise ValueError(f"zone names are not unique: {names}")
        kinds = [z.kind for z in self.zones]
        n_b = kinds.count(ZoneKind.building)
        if kinds != [ZoneKind.building] * n_b + [ZoneKind.server] * (len(kinds) - n_b):
            raise ValueError("list the building zones first, then the server zones")
        seen: dict[frozenset[str], float] = {}
        for c in self.couplings:
            for end in (c.a, c.b):
                if end not in names:
                    raise ValueError(f"coupling names unknown zone {end!r}")
            if c.a == c.b:
                raise ValueError(f"zone {c.a!r} is coupled to itself")
            key = frozenset((c.a, c.b))
            if key in seen and seen[key] != c.beta_kw_per_k:
                raise ValueError(
                    f"asymmetric coupling {c.a}–{c.b}: {seen[key]} and {c.beta_kw_per_k} kW/K"
                )
            seen[key] = c.beta_kw_per_k
        servers = [z for z in self.zones if z.kind is ZoneKind.server]
        if len(self.plant.server_loads_mean_kw) != len(servers):
            raise ValueError("plant.server_loads_mean_kw needs one mean per server zone")
        if len(self.initial_state.theta_degc) != len(self.zones):
            raise ValueError("initial_state.theta_degc needs one temperature per zone")
        if not self.plant.e_bat_min_kwh <= self.initial_state.e_bat_kwh <= self.plant.e_bat_max_kwh:
            raise ValueError("initial_state.e_bat_kwh lies outside the battery limits")
        return self

    @model_serializer(mode="wrap")
    def _default_ranges_left_out(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # A description whose plausible ranges are the defaults dumps (and so hashes, and is
        # stored in a run's config) as it did before the section existed: the runs recorded
        # before keep their building fingerprint, and resume with the same run record.
        data = handler(self)
        if self.plausible == Plausible():
            data.pop("plausible", None)
        if self.alarms == Alarms():   # likewise the alarm rules (issue 30)
            data.pop("alarms", None)
        return data

    # --- index helpers -------------------------------------------------------------
    @property
    def n_zones(self) -> int:
        return len(self.zones)

    @cached_property
    def building_idx(self) -> np.ndarray:
        """Indices of the building (heated) zones."""
        return np.array([i for i, z in enumerate(self.zones) if z.kind is ZoneKind.building])

    @cached_property
    def server_idx(self) -> np.ndarray:
        """Indices of the server zones."""
        return np.array([i for i, z in enumerate(self.zones) if z.kind is ZoneKind.server])

    @property
    def zone_names(self) -> list[str]:
        return [z.name for z in self.zones]

    def vector(self, field: str) -> np.ndarray:
        """A per-zone field as an array, e.g. ``vector("c_th_kwh_per_k")``."""
        return np.array([float(getattr(z, field)) for z in self.zones])

    @cached_property
    def beta_matrix_kw_per_k(self) -> np.ndarray:
        """Symmetric inter-zone conductance matrix β [kW/K], zero diagonal."""
        idx = {n: i for i, n in enumerate(self.zone_names)}
        beta = np.zeros((self.n_zones, self.n_zones))
        for c in self.couplings:
            beta[idx[c.a], idx[c.b]] = beta[idx[c.b], idx[c.a]] = c.beta_kw_per_k
        return beta

    @cached_property
    def comfort_weights(self) -> np.ndarray:
        """w_b,i = C_i / Σ_building C_j for the building zones (DESIGN §2.3)."""
        c = self.vector("c_th_kwh_per_k")[self.building_idx]
        return c / c.sum()

    @cached_property
    def server_weights(self) -> np.ndarray:
        """w_s,i = C_i / Σ_server C_j for the server zones (DESIGN §2.3)."""
        c = self.vector("c_th_kwh_per_k")[self.server_idx]
        return c / c.sum()

    @cached_property
    def metric_weights(self) -> np.ndarray:
        """w_i = C_i / Σ_all C_j, the weights of WARE/WMARE (DESIGN §6)."""
        c = self.vector("c_th_kwh_per_k")
        return c / c.sum()

    def fingerprint(self) -> str:
        """A short content hash: which description a run was made with."""
        # A description without provenance hashes as it did before the field existed.
        exclude = {"provenance"} if self.provenance is None else None
        blob = json.dumps(self.model_dump(mode="json", exclude=exclude), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


THERMAL_ZONE_FIELDS = frozenset({"c_th_kwh_per_k", "h_air_kw_per_k", "h_ground_kw_per_k",
                                 "server_mean_kw"})
"""The zone parameters of the gray-box model that ``ems identify`` fits (with the couplings'
``beta_kw_per_k``): what a controller's model description may change (issue 17)."""


def model_differences(building: Building, model: Building) -> list[str]:
    """Where ``model`` differs from ``building`` beyond the thermal parameters identify fits.

    A controller runs ``model``'s dynamics against ``building``'s plant: the zones (names,
    kinds, order, limits and every other zone field), the couplings' pairs, the site, plant,
    prices and OCP settings must be the same; C, H_air, H_ground, the servers' mean heat and
    the couplings' β may differ. Empty: it fits.
    """
    out: list[str] = []
    if building.zone_names != model.zone_names:
        out.append(f"zones {building.zone_names} vs {model.zone_names}")
    else:
        for a, b in zip(building.zones, model.zones, strict=True):
            da = a.model_dump(exclude=set(THERMAL_ZONE_FIELDS))
            db = b.model_dump(exclude=set(THERMAL_ZONE_FIELDS))
            out.extend(f"zones[{a.name}].{f}" for f in da if da[f] != db[f])
    pairs = [(c.a, c.b) for c in building.couplings]
    if pairs != [(c.a, c.b) for c in model.couplings]:
        out.append("couplings (which zones are coupled)")
    for section in ("site", "plant", "prices", "ocp"):
        da, db = getattr(building, section).model_dump(), getattr(model, section).model_dump()
        out.extend(f"{section}.{f}" for f in da if da[f] != db[f])
    return out


DEFAULT_BUILDING_FILE = "building.yaml"
_YAML_KINDS = {str: "string", int: "number", float: "number", bool: "boolean", list: "list"}


def load_building(path: str | Path | None = None) -> Building:
    """Load and validate a building description (the shipped default when ``path`` is None).

    A file that is missing, unreadable, not YAML, not a mapping or not a valid description
    raises :class:`InvalidInput` (``field="building_file"``) with one line naming the file and
    the first problem (for pydantic: the first bad field and the count of others), so a
    command or a service log says what to fix instead of dumping a traceback.
    """
    if path is None:
        where = "the shipped building description"
        text = resources.files("shared.data").joinpath(DEFAULT_BUILDING_FILE).read_text()
    else:
        where = f"building file {path}"
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise InvalidInput(f"{where}: no such file", field="building_file") from None
        except IsADirectoryError:
            raise InvalidInput(f"{where}: is a directory", field="building_file") from None
        except UnicodeDecodeError:
            raise InvalidInput(f"{where}: not UTF-8 text", field="building_file") from None
        except OSError as exc:
            raise InvalidInput(f"{where}: {exc.strerror or exc}", field="building_file") from None
    try:
        # libyaml's safe loader where PyYAML has it: the same objects, a tenth of the time
        # (the pure-Python parse was most of a command's time before it refuses its input)
        raw = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise InvalidInput(f"{where}: not valid YAML ({problem}{at})",
                           field="building_file") from None
    if not isinstance(raw, dict):
        what = ("is empty" if raw is None
                else f"holds a {_YAML_KINDS.get(type(raw), type(raw).__name__)}")
        raise InvalidInput(f"{where}: {what}, not a building description (a mapping with "
                           "site, zones, plant, …)", field="building_file")
    try:
        return Building.model_validate(raw)
    except ValidationError as exc:
        raise InvalidInput(f"{where}: {validation_summary(exc.errors())}",
                           field="building_file") from None
