"""Zone heating and cooling capacities dimensioned from design loads (issue 17, item 2).

An HVAC designer sizes a zone's heating and cooling for the load that holds it at its
set-point under design conditions. Here the physics is the twin's (DESIGN §3,
``services/twin/fmu/resems_twin.c``), solved in steady state at every step of a boundary data
set (DESIGN §4), and the design condition is a percentile of the resulting load series:

* **Set-points.** θ_set (``ocp.theta_set_degc``, 22 °C) in the building zones, the upper
  limit of the server band (``ocp.server_band_degc[1]``, 21 °C) in the server rooms.
* **Neighbours** are at their own set-points: a coupling β_ij carries β_ij·(θ_set,j − θ_set,i).
* **Two nodes per zone, in steady state.** The air node is held at the set-point. The mass
  node settles where its flows balance: (1 − s)·H_air to the ambient air, H_ground to the
  data set's θ_ground, the mass share of the sun and of the plant's heat, and H_am to the air
  node. So the mass path is a series conductance between air node and ambient (and ground),
  and only the part H_am/D of heat put into the mass node reaches the air node (D the mass
  node's total conductance) — heating delivered 80 % to the mass node
  (``twin.hvac_share_on_air_node`` 0.2) partly leaks out through the walls.
* **Gains as the twin applies them.** Ventilation 0.3·H_air × occupancy on the air node;
  occupants 0.1 kW/person × persons/m² × floor × occupancy and plug loads 40 % of
  (|P_dem| − ΣP_server) shared by floor area, on the air node; sun windows × g 0.5 ×
  façade irradiance, 70 % air / 30 % mass; the metered server power in its room, split
  like the plant's heat.
* **Heating case:** no sun, no occupants, no plug loads (design practice: internal and solar
  gains are not counted on), ventilation at the step's occupancy (a loss, so it is kept).
  **Cooling case:** every gain and the ventilation at the step's occupancy.
* **Design load** = the value of the load series exceeded in at most ``100 − percentile`` %
  of the steps (default the 99th percentile, "the coldest / hottest 1 % of hours"), taken
  with :data:`PERCENTILE_METHOD`. **Capacity** = design load × (1 + margin), rounded up to
  :data:`CAPACITY_STEP_KW`, never below 0; server rooms get no heating.

Pure functions on numpy arrays and pandas frames; no I/O. ``ems building design-loads``
(``services/orchestrator/cli/building_cli.py``) is the shell; docs/design-loads.md the method.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import pandas as pd
import yaml

from shared.boundary.build import facade_column, server_column
from shared.building import Building
from shared.errors import InvalidInput

DEFAULT_PERCENTILE = 99.0
"""Design condition: the load exceeded in only 1 % of the steps."""
DEFAULT_MARGIN = 0.15
"""Safety margin on the design load (pick-up after setback, ageing, model error) [-]."""
CAPACITY_STEP_KW = 5.0
"""Capacities are rounded up to a multiple of this [kW], like catalogue sizes."""
PERCENTILE_METHOD: Final = "inverted_cdf"
"""numpy's quantile method: the smallest observed value v with share(x ≤ v) ≥ p, so the design
load is one of the series' own values and is exceeded in at most (1 − p) of the steps."""
W_PER_KW = 1000.0


@dataclass(frozen=True)
class Gains:
    """Per-step, per-zone heat flows and conductances as the twin applies them, (T, n) [kW]."""

    q_plug_kw: np.ndarray
    q_occupants_kw: np.ndarray
    q_sun_kw: np.ndarray
    q_server_kw: np.ndarray
    h_vent_kw_per_k: np.ndarray

    def without_internal_and_sun(self) -> Gains:
        """The heating design case: no plug loads, occupants or sun (ventilation and server
        heat kept)."""
        zero = np.zeros_like(self.q_plug_kw)
        return Gains(q_plug_kw=zero, q_occupants_kw=zero, q_sun_kw=zero,
                     q_server_kw=self.q_server_kw, h_vent_kw_per_k=self.h_vent_kw_per_k)


@dataclass(frozen=True)
class ZoneDesign:
    """One zone's design loads and capacities [kW]; loads and capacities as magnitudes."""

    zone: str
    setpoint_degc: float
    heat_load_kw: float
    cool_load_kw: float
    heat_current_kw: float
    cool_current_kw: float
    heat_proposed_kw: float
    cool_proposed_kw: float

    def as_json(self) -> dict[str, Any]:
        return {k: (round(v, 2) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class DesignResult:
    zones: list[ZoneDesign]
    percentile: float
    margin: float
    steps: int
    coincident_heat_load_kw: float
    """The design percentile of the building's total heating load (what the CHP and the
    boilers must supply together); zones peak together in cold weather, so it lies close to
    the sum of the zones' design loads."""
    coincident_cool_load_kw: float

    def proposed(self, kind: str) -> dict[str, float]:
        """Proposed capacities per zone name; ``kind`` "heat" or "cool"."""
        return {z.zone: getattr(z, f"{kind}_proposed_kw") for z in self.zones}

    def as_json(self) -> dict[str, Any]:
        return {"percentile": self.percentile, "margin": self.margin, "steps": self.steps,
                "percentile_method": PERCENTILE_METHOD, "capacity_step_kw": CAPACITY_STEP_KW,
                "coincident_heat_load_kw": round(self.coincident_heat_load_kw, 2),
                "coincident_cool_load_kw": round(self.coincident_cool_load_kw, 2),
                "zones": [z.as_json() for z in self.zones]}


# --- the twin's physics in steady state ---------------------------------------------------------


def setpoints_degc(building: Building) -> np.ndarray:
    """Design set-points per zone [°C]: θ_set in building zones, the server band's upper limit
    in server rooms."""
    theta = np.full(building.n_zones, float(building.ocp.theta_set_degc))
    theta[building.server_idx] = float(building.ocp.server_band_degc[1])
    return theta


def h_air_mass_kw_per_k(building: Building) -> np.ndarray:
    """H_am,i = α_i(1 − α_i)·C_i / τ [kW/K] (DESIGN §3), as the twin computes it."""
    c = building.vector("c_th_kwh_per_k")
    alpha = building.vector("air_fraction")
    return alpha * c * (1.0 - alpha) * c / (c * building.twin.air_mass_time_constant_h)


def _column(boundary: pd.DataFrame, name: str) -> np.ndarray:
    if name not in boundary.columns:
        raise InvalidInput(f"the boundary table lacks the column {name!r}", column=name)
    values = boundary[name].to_numpy(float)
    if not np.isfinite(values).all():
        raise InvalidInput(f"the boundary column {name!r} holds NaN or infinite values",
                           column=name)
    return values


def gains_kw(building: Building, boundary: pd.DataFrame) -> Gains:
    """The twin's gains at every row of a boundary table (DESIGN §3; ``forcing()`` in
    resems_twin.c): plug, occupant and sun heat, server heat and the ventilation conductance."""
    tw = building.twin
    n_t, n = len(boundary), building.n_zones
    occ = np.clip(_column(boundary, "occupancy"), 0.0, 1.0)
    p_dem = _column(boundary, "p_dem_kw")
    q_server = np.zeros((n_t, n))
    for j, i in enumerate(building.server_idx):
        q_server[:, i] = np.maximum(-_column(boundary, server_column(j)), 0.0)
    non_server_kw = np.maximum(-p_dem - q_server.sum(axis=1), 0.0)
    floor = building.vector("floor_m2")
    floor_share = np.zeros(n)
    bidx = building.building_idx
    if len(bidx) and floor[bidx].sum() > 0:
        floor_share[bidx] = floor[bidx] / floor[bidx].sum()
    is_building = np.zeros(n)
    is_building[bidx] = 1.0
    irr = np.column_stack([np.maximum(_column(boundary, facade_column(z)), 0.0)
                           for z in building.zone_names])
    persons = building.vector("persons_per_m2") * floor * is_building
    return Gains(
        q_plug_kw=tw.plug_heat_fraction * non_server_kw[:, None] * floor_share[None, :],
        q_occupants_kw=tw.person_sensible_kw * occ[:, None] * persons[None, :],
        q_sun_kw=building.vector("windows_m2") * tw.window_g_value * irr / W_PER_KW,
        q_server_kw=q_server,
        h_vent_kw_per_k=(tw.ventilation_factor * occ[:, None]
                         * (building.vector("h_air_kw_per_k") * is_building)[None, :]),
    )


def steady_plant_heat_kw(building: Building, theta_air_degc: np.ndarray,
                         theta_ground_degc: np.ndarray, gains: Gains) -> np.ndarray:
    """The plant heat Q_i [kW] (> 0 heating, < 0 cooling) that holds every zone's air node at
    its set-point in steady state, neighbours at theirs, per step: shape (T, n).

    With T the set-point, s the share of H_air on the air node, h the plant's (and the
    servers') share on the air node, σ the sun's, and D = (1 − s)H_air + H_ground + H_am:

        mass:  0 = (1−s)H_air(θ_a − T_m) + H_g(θ_g − T_m) + (1−σ)S + (1−h)(Q + Q_srv) + H_am(T − T_m)
        air:   0 = h(Q + Q_srv) + P + O + σS + (H_v + sH_air)(θ_a − T) + Σβ(T_j − T) + H_am(T_m − T)

    Eliminating T_m gives Q + Q_srv = −G / (h + (1 − h)·H_am/D), with G the air node's balance
    without the plant and the mass path as the series term (H_am/D)·[(1−s)H_air(θ_a − T) +
    H_g(θ_g − T) + (1−σ)S].
    """
    tw = building.twin
    theta_set = setpoints_degc(building)
    h_air = building.vector("h_air_kw_per_k")
    h_g = building.vector("h_ground_kw_per_k")
    h_am = h_air_mass_kw_per_k(building)
    s, h, sigma = tw.h_air_share_on_air_node, tw.hvac_share_on_air_node, tw.sun_share_on_air_node
    beta = building.beta_matrix_kw_per_k
    q_neighbours = beta @ theta_set - beta.sum(axis=1) * theta_set      # Σ_j β_ij (T_j − T_i)
    d_air = np.asarray(theta_air_degc, float)[:, None] - theta_set[None, :]
    d_ground = np.asarray(theta_ground_degc, float)[:, None] - theta_set[None, :]
    d_mass = (1.0 - s) * h_air + h_g + h_am
    to_air = h_am / d_mass                       # share of heat put into the mass node that
    #                                              reaches the air node (the rest leaks out)
    mass_path = (1.0 - s) * h_air * d_air + h_g * d_ground + (1.0 - sigma) * gains.q_sun_kw
    g = (gains.q_plug_kw + gains.q_occupants_kw + sigma * gains.q_sun_kw
         + (gains.h_vent_kw_per_k + s * h_air) * d_air + q_neighbours + to_air * mass_path)
    q_total = -g / (h + (1.0 - h) * to_air)
    return q_total - gains.q_server_kw


def heating_load_series_kw(building: Building, boundary: pd.DataFrame) -> np.ndarray:
    """Heat needed per step and zone [kW, ≥ 0]: no sun, occupants or plug loads; 0 in server
    rooms (they have no heating)."""
    gains = gains_kw(building, boundary).without_internal_and_sun()
    q = steady_plant_heat_kw(building, _column(boundary, "theta_air_degc"),
                             _column(boundary, "theta_ground_degc"), gains)
    q = np.maximum(q, 0.0)
    q[:, building.server_idx] = 0.0
    return q


def cooling_load_series_kw(building: Building, boundary: pd.DataFrame) -> np.ndarray:
    """Cooling needed per step and zone [kW, ≥ 0, a magnitude]: every gain, ventilation and the
    metered server heat."""
    q = steady_plant_heat_kw(building, _column(boundary, "theta_air_degc"),
                             _column(boundary, "theta_ground_degc"), gains_kw(building, boundary))
    return np.maximum(-q, 0.0)


# --- design condition and capacity ---------------------------------------------------------------


def design_load_kw(series_kw: np.ndarray, percentile: float = DEFAULT_PERCENTILE) -> np.ndarray:
    """Per column, the load exceeded in at most (100 − percentile) % of the rows [kW]."""
    if not 0.0 < percentile <= 100.0:
        raise InvalidInput(f"percentile must lie in (0, 100], not {percentile}")
    x = np.asarray(series_kw, float)
    if x.shape[0] == 0:
        raise InvalidInput("the load series is empty")
    return np.asarray(np.quantile(x, percentile / 100.0, axis=0, method=PERCENTILE_METHOD))


def capacity_kw(design_load: float, margin: float = DEFAULT_MARGIN,
                step_kw: float = CAPACITY_STEP_KW) -> float:
    """design load × (1 + margin), rounded up to ``step_kw``, never below 0 [kW]."""
    if margin < 0 or not math.isfinite(margin):
        raise InvalidInput(f"margin must be a finite number ≥ 0, not {margin}")
    raw = max(float(design_load), 0.0) * (1.0 + margin)
    # a load that lands on a step within round-off stays on it
    return float(math.ceil(raw / step_kw - 1e-9) * step_kw)


def design(building: Building, boundary: pd.DataFrame, *, margin: float = DEFAULT_MARGIN,
           percentile: float = DEFAULT_PERCENTILE) -> DesignResult:
    """Design loads and proposed capacities of every zone from a boundary table (the rows of
    the chosen years)."""
    heat_series = heating_load_series_kw(building, boundary)
    cool_series = cooling_load_series_kw(building, boundary)
    heat = design_load_kw(heat_series, percentile)
    cool = design_load_kw(cool_series, percentile)
    theta_set = setpoints_degc(building)
    servers = set(building.server_idx.tolist())
    zones = [ZoneDesign(zone=z.name, setpoint_degc=float(theta_set[i]),
                        heat_load_kw=float(heat[i]), cool_load_kw=float(cool[i]),
                        heat_current_kw=z.q_heat_max_kw, cool_current_kw=z.q_cool_max_kw,
                        heat_proposed_kw=0.0 if i in servers else capacity_kw(heat[i], margin),
                        cool_proposed_kw=capacity_kw(cool[i], margin))
             for i, z in enumerate(building.zones)]
    return DesignResult(
        zones=zones, percentile=percentile, margin=margin, steps=len(boundary),
        coincident_heat_load_kw=float(design_load_kw(heat_series.sum(axis=1), percentile)),
        coincident_cool_load_kw=float(design_load_kw(cool_series.sum(axis=1), percentile)))


# --- the new building description ---------------------------------------------------------------


def bump_minor(version: str) -> str:
    """"1.0.0" → "1.1.0"; a suffix ("+id.…") is kept."""
    m = re.fullmatch(r"(\d+)\.(\d+)(?:\.\d+)?(.*)", version)
    if m is None:
        raise InvalidInput(f"building version {version!r} is not MAJOR.MINOR[.PATCH]")
    return f"{m[1]}.{int(m[2]) + 1}.0{m[3]}"


def with_capacities(building: Building, result: DesignResult,
                    provenance: dict[str, Any]) -> Building:
    """The description with the proposed capacities, its minor version bumped and
    ``provenance`` recorded."""
    heat, cool = result.proposed("heat"), result.proposed("cool")
    zones = [z.model_copy(update={"q_heat_max_kw": heat[z.name], "q_cool_max_kw": cool[z.name]})
             for z in building.zones]
    data = building.model_dump(mode="json")
    data.update(zones=[z.model_dump(mode="json") for z in zones],
                version=bump_minor(building.version), provenance=provenance)
    return Building.model_validate(data)


def _replace_number(line: str, key: str, value: float) -> tuple[str, int]:
    return re.subn(rf"(\b{key}:\s*)-?[0-9.eE+-]+", lambda m: f"{m[1]}{value:g}", line)


def _without_previous_design(lines: list[str]) -> list[str]:
    """The lines without what an earlier ``--write`` added: its header comment (the lines before
    the description's own first line, ``# resEMS building description``) and its top-level
    ``provenance:`` block."""
    head = next((k for k, line in enumerate(lines)
                 if line.startswith("# resEMS building description")), 0)
    if not all(line.startswith("#") for line in lines[:head]):
        head = 0
    out = lines[head:]
    start = next((k for k, line in enumerate(out) if line.startswith("provenance:")), None)
    if start is None:
        return out
    end = next((k for k in range(start + 1, len(out))
                if out[k].strip() and not out[k][0].isspace() and not out[k].startswith("#")),
               len(out))
    rest = out[:start] + out[end:]
    while rest and not rest[-1].strip():   # the blank line the block was set off by
        rest.pop()
    return rest


def _text_edit(text: str, new: Building, comment: str) -> str | None:
    """The original text with the capacities and version replaced (comments and layout kept);
    None when the layout is not one zone per line."""
    lines = _without_previous_design(text.splitlines(keepends=True))
    by_name = {z.name: z for z in new.zones}
    done: set[str] = set()
    version_done = False
    for k, line in enumerate(lines):
        m = re.search(r"\bname:\s*([a-z][a-z0-9_]*)\b", line)
        if m and m[1] in by_name and "q_heat_max_kw" in line and "q_cool_max_kw" in line:
            z = by_name[m[1]]
            line, a = _replace_number(line, "q_heat_max_kw", z.q_heat_max_kw)
            line, b = _replace_number(line, "q_cool_max_kw", z.q_cool_max_kw)
            if a != 1 or b != 1:
                return None
            lines[k] = line
            done.add(z.name)
        elif not version_done and re.match(r"version:\s", line):
            lines[k] = f'version: "{new.version}"\n'
            version_done = True
    if done != set(by_name) or not version_done or any(
            line.startswith("provenance:") for line in lines):
        return None
    prov = yaml.safe_dump({"provenance": new.provenance}, sort_keys=False, allow_unicode=True,
                          width=100)
    body = "".join(lines)
    return comment + body + ("" if body.endswith("\n") else "\n") + "\n" + prov


def _loads_as(text: str, building: Building) -> bool:
    # compared as data: a Building caches numpy arrays, which == does not reduce to a bool
    loaded = Building.model_validate(yaml.safe_load(text))
    return bool(loaded.model_dump(mode="json") == building.model_dump(mode="json"))


def design_building_yaml(original_text: str, new: Building, comment_lines: list[str]) -> str:
    """The new description's YAML: a copy of ``original_text`` with the new capacities, version
    and provenance, headed by ``comment_lines``; if the original's layout does not allow a
    faithful edit, a fresh dump of ``new``. The result is checked to load back as ``new``."""
    comment = "".join(f"# {c}\n" for c in comment_lines)
    text = _text_edit(original_text, new, comment)
    if text is None or not _loads_as(text, new):
        text = comment + yaml.safe_dump(new.model_dump(mode="json"), sort_keys=False,
                                        allow_unicode=True, width=100)
    if not _loads_as(text, new):  # pragma: no cover - a dump of the model is exact
        raise InvalidInput("the new building description does not load back as computed")
    return text
