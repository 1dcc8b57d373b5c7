"""What a step record may hold, derived from the building description (DESIGN §2, §7, §10).

Pure: a :class:`RecordRules` is built once from the :class:`~shared.building.Building` the
datastore serves and checks every record before anything is stored. The same rules write the
bounds into the datastore's OpenAPI document, so a client can see them:

* per-zone lists have the building's zone count (``q_heat_kw`` one value per heated zone,
  ``p_server_kw`` one per server zone, every other list one per zone);
* temperatures lie in the building's plausible ranges (``plausible`` in its description:
  zones, measured and predicted, and the ambient), residuals within the zone range's width;
* powers keep the signs of DESIGN §2.2 (heating, CHP, boiler and PV ≥ 0; cooling and loads
  ≤ 0), each up to :data:`POWER_TOLERANCE_KW` of the wrong sign (solver and meter noise);
* a decided move (the record's ``q_heat_kw`` … ``p_chp_kw``, its ``next_move``) stays within
  the plant's limits, zone by zone, + :data:`POWER_TOLERANCE_KW`; what the gateway measured
  (``delivered``) within :data:`POWER_LIMIT_MULTIPLE` times them; a load within what the site
  can supply at once (grid import, CHP, battery, PV peak); the grid within
  :data:`POWER_LIMIT_MULTIPLE` times its connection;
* the battery energy lies between empty and the capacity, ± :data:`E_BAT_TOLERANCE_FRACTION`
  of the capacity;
* ``cost_terms`` holds only the keys of :data:`~shared.schemas.datastore.COST_TERMS`,
  ``degraded`` only entries that start with a flag of
  :data:`~shared.schemas.datastore.DEGRADED_FLAGS`.

A record breaking one is refused (422) naming the field, e.g. ``steps[3].theta_degc[8]``.
"""

from __future__ import annotations

import copy
import math
import operator
import re
from dataclasses import dataclass
from typing import Any

from shared.building import Building
from shared.errors import InvalidInput
from shared.schemas.controller import MAX_HORIZON_STEPS
from shared.schemas.datastore import (
    COST_TERMS,
    DEGRADED_FLAGS,
    DEGRADED_PATTERN,
    JSON_NUMBER_ABS_MAX,
    StepRecord,
)

POWER_LIMIT_MULTIPLE = 2.0
"""What a gateway measured (``delivered``) and the grid may reach: twice the plant's limit. A
real site's meters and connection differ from its description; a decided move stays within
×1 (the OCP's bounds, the fallbacks' clipping)."""
POWER_TOLERANCE_KW = 1.0
"""Added to every power bound, on the limit's side and on the wrong sign's: solver round-off
(a decided 0 kW of heating is −1e-9 kW) and meter noise, also where a limit is 0 kW."""
E_BAT_TOLERANCE_FRACTION = 0.01
"""The battery energy may lie 1 % of the capacity outside [0, capacity]: meter rounding."""
_DEGRADED = re.compile(DEGRADED_PATTERN.removeprefix("^").removesuffix("$"))


@dataclass(frozen=True)
class Bound:
    """Closed interval of a scalar field, or of every element of a list field; a list's
    elements may each have their own (``zone_lo`` / ``zone_hi``, within [lo, hi])."""

    lo: float
    hi: float
    width: int | None = None  # list length; None: a scalar
    zone_lo: tuple[float, ...] | None = None
    zone_hi: tuple[float, ...] | None = None

    def holds(self, value: float) -> bool:
        return math.isfinite(value) and self.lo <= value <= self.hi

    def element(self, i: int) -> tuple[float, float]:
        if self.zone_lo is None or self.zone_hi is None:
            return self.lo, self.hi
        return self.zone_lo[i], self.zone_hi[i]


def _limits(lo_kw: list[float], hi_kw: list[float]) -> Bound:
    """Per-element bounds [kW], each widened by the tolerance."""
    lo = tuple(v - POWER_TOLERANCE_KW for v in lo_kw)
    hi = tuple(v + POWER_TOLERANCE_KW for v in hi_kw)
    return Bound(min(lo), max(hi), len(lo), lo, hi)


def _supply(limit_kw: float, multiple: float = 1.0) -> Bound:
    """0 .. multiple × limit: heat or power a plant gives (≥ 0)."""
    return Bound(-POWER_TOLERANCE_KW, multiple * limit_kw + POWER_TOLERANCE_KW)


def _demand(limit_kw: float, multiple: float = 1.0) -> Bound:
    """−multiple × limit .. 0: cooling or a load (≤ 0)."""
    return Bound(-multiple * limit_kw - POWER_TOLERANCE_KW, POWER_TOLERANCE_KW)


def _both(limit_kw: float, multiple: float = 1.0) -> Bound:
    return Bound(-multiple * limit_kw - POWER_TOLERANCE_KW, multiple * limit_kw + POWER_TOLERANCE_KW)


def _width(bound: Bound, n: int) -> Bound:
    return Bound(bound.lo, bound.hi, n)


def _moves(b: Building, multiple: float) -> dict[str, Bound]:
    """The bounds of a move's fields: decided (``multiple`` 1) or delivered."""
    p = b.plant
    heat_max = [multiple * v for v in b.vector("q_heat_max_kw")[b.building_idx].tolist()]
    cool_max = [multiple * v for v in b.vector("q_cool_max_kw").tolist()]
    return {
        "q_heat_kw": _limits([0.0] * len(heat_max), heat_max),
        "q_cool_kw": _limits([-v for v in cool_max], [0.0] * len(cool_max)),
        "p_bat_kw": _both(p.p_bat_max_kw, multiple),
        "p_chp_kw": _supply(p.p_chp_max_kw, multiple),
        "q_rad_kw": _supply(p.q_rad_max_kw, multiple),
    }


@dataclass(frozen=True)
class RecordRules:
    """The building-derived limits of a :class:`StepRecord`."""

    ts_s: int
    n_zones: int
    bounds: dict[str, Bound]             # record field → bound (lists: per element)
    delivered: dict[str, Bound]          # known keys of ``delivered`` → bound
    next_move: dict[str, Bound]          # every key of a ``Move`` → bound
    horizon_rows_max: int = MAX_HORIZON_STEPS

    @classmethod
    def from_building(cls, b: Building) -> RecordRules:
        p = b.plant
        n, n_server = b.n_zones, len(b.server_idx)
        z_lo, z_hi = b.plausible.theta_zone_degc
        a_lo, a_hi = b.plausible.theta_air_degc
        residual_k = z_hi - z_lo   # no change of a zone's temperature is larger
        # The most power the site can bring to its loads: grid, CHP, battery and PV at once.
        supply_kw = p.p_grid_max_kw + p.p_chp_max_kw + p.p_bat_max_kw + p.pv_peak_kwp
        e_tol = E_BAT_TOLERANCE_FRACTION * p.e_bat_capacity_kwh
        grid = Bound(POWER_LIMIT_MULTIPLE * p.p_grid_min_kw - POWER_TOLERANCE_KW,
                     POWER_LIMIT_MULTIPLE * p.p_grid_max_kw + POWER_TOLERANCE_KW)
        decided = {**_moves(b, 1.0), "p_grid_kw": grid}
        measured = {**_moves(b, POWER_LIMIT_MULTIPLE), "p_grid_kw": grid}
        bounds = {
            "theta_degc": Bound(z_lo, z_hi, n),
            "theta_air_degc": Bound(a_lo, a_hi),
            "x_hat_next_degc": Bound(z_lo, z_hi, n),
            "eps_tilde_0": Bound(-residual_k, residual_k, n),
            "eps_tilde_horizon": Bound(-residual_k, residual_k, n),
            "residual_prev": Bound(-residual_k, residual_k, n),
            "e_bat_kwh": Bound(-e_tol, p.e_bat_capacity_kwh + e_tol),
            "p_dem_kw": _demand(supply_kw),
            "p_server_kw": _width(_demand(supply_kw), n_server),
            "p_pv_kw": _supply(p.pv_peak_kwp, POWER_LIMIT_MULTIPLE),
            **{k: decided[k] for k in ("q_heat_kw", "q_cool_kw", "p_bat_kw", "p_chp_kw",
                                       "p_grid_kw")},
        }
        return cls(ts_s=b.ocp.ts_s, n_zones=n, bounds=bounds, delivered=measured,
                   next_move=decided)

    # --- checking ----------------------------------------------------------------------
    def check(self, record: StepRecord, where: str = "") -> None:
        """Raise :class:`InvalidInput` naming the first field of ``record`` out of its bounds."""
        for name, bound in self.bounds.items():
            value = getattr(record, name)
            if value is None:
                continue
            if name == "eps_tilde_horizon":
                if len(value) > self.horizon_rows_max:
                    raise _invalid(f"{where}{name}", record.step,
                                   f"has {len(value)} rows, at most {self.horizon_rows_max}")
                if value and all(len(row) == bound.width for row in value) and \
                        bound.lo <= min(map(min, value)) and max(map(max, value)) <= bound.hi:
                    continue  # the common case at C speed; else find the row at fault
                for r, row in enumerate(value):
                    _check_value(f"{where}{name}[{r}]", record.step, row, bound)
            else:
                _check_value(f"{where}{name}", record.step, value, bound, typed=True)
        for key, bound in self.delivered.items():
            value = (record.delivered or {}).get(key)
            if value is not None:
                _check_value(f"{where}delivered.{key}", record.step, value, bound)
        if record.next_move is not None:   # the plan's move for k+1: a decided move
            for key, bound in self.next_move.items():
                _check_value(f"{where}next_move.{key}", record.step,
                             getattr(record.next_move, key), bound, typed=True)
        for key in record.cost_terms:
            if key not in COST_TERMS:
                raise _invalid(f"{where}cost_terms.{key}", record.step,
                               f"is not a cost term; the keys are {', '.join(COST_TERMS)}")
        for i, entry in enumerate(record.degraded):
            if _DEGRADED.fullmatch(entry) is None:
                raise _invalid(f"{where}degraded[{i}]", record.step,
                               f"= {entry[:80]!r} does not start with a flag followed by "
                               f"': ' and its reason; the flags are {', '.join(DEGRADED_FLAGS)}")

    # --- the OpenAPI document ----------------------------------------------------------
    def record_json_schema(self, base: dict[str, Any]) -> dict[str, Any]:
        """``base`` (StepRecord's JSON schema) with these bounds and list lengths added."""
        schema = copy.deepcopy(base)
        schema["title"] = "StepRecordIn"
        props = schema["properties"]
        for name, bound in self.bounds.items():
            if name == "eps_tilde_horizon":
                _patch(props[name], Bound(bound.lo, bound.hi, None),
                       rows=(self.horizon_rows_max, bound.width))
            else:
                _patch(props[name], bound)
        delivered = next(m for m in props["delivered"]["anyOf"] if m.get("type") == "object")
        delivered["properties"] = {}
        for key, bound in self.delivered.items():
            prop = _number_schema(bound)
            delivered["properties"][key] = {"anyOf": [prop, {"type": "null"}]}
        # next_move: a move, with the keys of a delivered move (all required), decided bounds
        move: dict[str, Any] = {"type": "object", "additionalProperties": False,
                                "required": list(self.next_move), "properties": {
                                    key: _number_schema(bound)
                                    for key, bound in self.next_move.items()}}
        props["next_move"] = {"anyOf": [move, {"type": "null"}], "default": None,
                              "description": props["next_move"].get("description", "")}
        terms = {"type": "number", "minimum": -JSON_NUMBER_ABS_MAX,
                 "maximum": JSON_NUMBER_ABS_MAX}
        props["cost_terms"] = {**props["cost_terms"], "type": "object",
                               "propertyNames": {"enum": list(COST_TERMS)},
                               "additionalProperties": terms}
        props["degraded"] = {**props["degraded"], "type": "array",
                             "items": {"type": "string", "pattern": DEGRADED_PATTERN}}
        schema["description"] = (
            (schema.get("description") or "") + "\n\nBounds come from the building "
            "description: temperatures within its plausible ranges (zones "
            f"{self.bounds['theta_degc'].lo:g}..{self.bounds['theta_degc'].hi:g} °C, ambient "
            f"{self.bounds['theta_air_degc'].lo:g}..{self.bounds['theta_air_degc'].hi:g} °C); "
            "powers with DESIGN §2.2's signs, a decided move within the plant's limits per "
            f"zone, a delivered one within {POWER_LIMIT_MULTIPLE:g}× them, loads within what "
            f"the site can supply, each ± {POWER_TOLERANCE_KW:g} kW; battery energy within "
            f"0..capacity ± {E_BAT_TOLERANCE_FRACTION:.0%}; per-zone lists have the "
            "building's zone count. `time_utc` must be the run's start + step·T_s "
            f"(T_s = {self.ts_s} s), and `step` within the run's `n_steps`, else 409.")
        return schema


def _invalid(field: str, step: int, what: str) -> InvalidInput:
    return InvalidInput(f"step {step}: {field} {what}", field=field, step=step)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_value(field: str, step: int, value: Any, bound: Bound, *, typed: bool = False) -> None:
    """``typed``: a field of a validated record, whose list items are floats (never NaN)."""
    if bound.width is None:
        if not _is_number(value):
            raise _invalid(field, step, f"= {value!r} is not a number")
        if not bound.holds(float(value)):
            raise _invalid(field, step, f"= {value!r} lies outside [{bound.lo:g}, {bound.hi:g}]")
        return
    if not isinstance(value, list):
        raise _invalid(field, step, f"= {value!r} is not a list of {bound.width} numbers")
    if len(value) != bound.width:
        raise _invalid(field, step, f"has {len(value)} values; the building needs {bound.width}")
    if value and (typed or all(type(v) is float for v in value)):
        # the common case, at C speed (floats, and no NaN: the schema refused it)
        if bound.zone_lo is None or bound.zone_hi is None:
            if bound.lo <= min(value) and max(value) <= bound.hi:
                return
        elif all(map(operator.le, bound.zone_lo, value)) and \
                all(map(operator.le, value, bound.zone_hi)):
            return
    for i, v in enumerate(value):
        lo, hi = bound.element(i)
        if not _is_number(v) or not (math.isfinite(float(v)) and lo <= v <= hi):
            raise _invalid(f"{field}[{i}]", step, f"= {v!r} lies outside [{lo:g}, {hi:g}]")


def _number_schema(bound: Bound) -> dict[str, Any]:
    prop: dict[str, Any] = ({"type": "array", "items": {"type": "number"}}
                            if bound.width is not None else {"type": "number"})
    _patch(prop, bound)
    return prop


def _patch(prop: dict[str, Any], bound: Bound, rows: tuple[int, int | None] | None = None) -> None:
    """Write ``bound`` into a property schema (through ``anyOf`` with null)."""
    for member in prop.get("anyOf", [prop]):
        if member.get("type") == "null":
            continue
        if rows is not None:
            member["maxItems"] = rows[0]
            inner = member["items"]
            if rows[1] is not None:
                inner["minItems"] = inner["maxItems"] = rows[1]
            inner["items"] = {"type": "number", "minimum": bound.lo, "maximum": bound.hi}
        elif member.get("type") == "array":
            if bound.width is not None:
                member["minItems"] = member["maxItems"] = bound.width
            member["items"] = {"type": "number", "minimum": bound.lo, "maximum": bound.hi}
            if bound.zone_lo is not None and bound.zone_hi is not None:
                # JSON Schema 2020-12 (OpenAPI 3.1): one bound per zone
                member["prefixItems"] = [{"type": "number", "minimum": lo, "maximum": hi}
                                         for lo, hi in zip(bound.zone_lo, bound.zone_hi,
                                                           strict=True)]
        else:
            member["minimum"], member["maximum"] = bound.lo, bound.hi
