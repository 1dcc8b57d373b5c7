"""What a step record may hold, derived from the building description (DESIGN §2, §7, §10).

Pure: a :class:`RecordRules` is built once from the :class:`~shared.building.Building` the
datastore serves and checks every record before anything is stored. The same rules write the
bounds into the datastore's OpenAPI document, so a client can see them:

* per-zone lists have the building's zone count (``q_heat_kw`` one value per heated zone,
  ``p_server_kw`` one per server zone, every other list one per zone);
* temperatures lie in :data:`TEMPERATURE_RANGE_DEGC`, residuals within its width;
* every power's magnitude is at most :data:`POWER_LIMIT_MULTIPLE` times its plant limit plus
  :data:`POWER_TOLERANCE_KW`;
* the battery energy lies between empty and the capacity, ± :data:`E_BAT_TOLERANCE_FRACTION`
  of the capacity.

A record breaking one is refused (422) naming the field, e.g. ``steps[3].theta_degc[8]``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

from shared.building import Building
from shared.errors import InvalidInput
from shared.schemas.controller import MAX_HORIZON_STEPS
from shared.schemas.datastore import StepRecord

TEMPERATURE_RANGE_DEGC = (-90.0, 100.0)
"""Any zone, ambient or predicted temperature [°C]: from below the coldest air measured on
Earth (−89.2 °C) to boiling water. Outside, the number is not a building's temperature."""
RESIDUAL_MAX_K = TEMPERATURE_RANGE_DEGC[1] - TEMPERATURE_RANGE_DEGC[0]
"""Largest magnitude of a residual or its estimate per step [K]: the width of the range."""
POWER_LIMIT_MULTIPLE = 2.0
"""A power may reach twice its plant limit: measured loads and PV are not clipped by the plant
and a real site's meters differ from its description; a decided move stays within ×1."""
POWER_TOLERANCE_KW = 1.0
"""Added to every power bound, so that a limit of 0 kW (no CHP) still allows solver noise."""
E_BAT_TOLERANCE_FRACTION = 0.01
"""The battery energy may lie 1 % of the capacity outside [0, capacity]: meter rounding."""


@dataclass(frozen=True)
class Bound:
    """Closed interval of a scalar field, or of every element of a list field."""

    lo: float
    hi: float
    width: int | None = None  # list length; None: a scalar

    def holds(self, value: float) -> bool:
        return math.isfinite(value) and self.lo <= value <= self.hi


def _power(limit_kw: float) -> Bound:
    hi = POWER_LIMIT_MULTIPLE * abs(limit_kw) + POWER_TOLERANCE_KW
    return Bound(-hi, hi)


@dataclass(frozen=True)
class RecordRules:
    """The building-derived limits of a :class:`StepRecord`."""

    ts_s: int
    n_zones: int
    bounds: dict[str, Bound]             # record field → bound (lists: per element)
    delivered: dict[str, Bound]          # known keys of ``delivered`` → bound
    horizon_rows_max: int = MAX_HORIZON_STEPS

    @classmethod
    def from_building(cls, b: Building) -> RecordRules:
        p = b.plant
        n, n_heated, n_server = b.n_zones, len(b.building_idx), len(b.server_idx)
        t_lo, t_hi = TEMPERATURE_RANGE_DEGC
        # The most power the site can bring to its loads: grid, CHP, battery and PV at once.
        supply_kw = p.p_grid_max_kw + p.p_chp_max_kw + p.p_bat_max_kw + p.pv_peak_kwp
        heat_kw = max(b.vector("q_heat_max_kw"), default=0.0)
        cool_kw = max(b.vector("q_cool_max_kw"), default=0.0)
        e_tol = E_BAT_TOLERANCE_FRACTION * p.e_bat_capacity_kwh
        temperature = Bound(t_lo, t_hi)
        residual = Bound(-RESIDUAL_MAX_K, RESIDUAL_MAX_K)
        grid = _power(max(-p.p_grid_min_kw, p.p_grid_max_kw))
        heat, cool = _power(heat_kw), _power(cool_kw)
        bounds = {
            "theta_degc": Bound(t_lo, t_hi, n),
            "theta_air_degc": temperature,
            "x_hat_next_degc": Bound(t_lo, t_hi, n),
            "eps_tilde_0": Bound(residual.lo, residual.hi, n),
            "eps_tilde_horizon": Bound(residual.lo, residual.hi, n),
            "residual_prev": Bound(residual.lo, residual.hi, n),
            "e_bat_kwh": Bound(-e_tol, p.e_bat_capacity_kwh + e_tol),
            "p_dem_kw": _power(supply_kw),
            "p_server_kw": Bound(-_power(supply_kw).hi, _power(supply_kw).hi, n_server),
            "p_pv_kw": _power(p.pv_peak_kwp),
            "q_heat_kw": Bound(heat.lo, heat.hi, n_heated),
            "q_cool_kw": Bound(cool.lo, cool.hi, n),
            "p_bat_kw": _power(p.p_bat_max_kw),
            "p_chp_kw": _power(p.p_chp_max_kw),
            "p_grid_kw": grid,
        }
        delivered = {
            "q_heat_kw": Bound(heat.lo, heat.hi, n_heated),
            "q_cool_kw": Bound(cool.lo, cool.hi, n),
            "p_bat_kw": bounds["p_bat_kw"],
            "p_chp_kw": bounds["p_chp_kw"],
            "q_rad_kw": _power(p.q_rad_max_kw),
            "p_grid_kw": grid,
        }
        return cls(ts_s=b.ocp.ts_s, n_zones=n, bounds=bounds, delivered=delivered)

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
        if record.next_move is not None:   # a move: the same keys and bounds as delivered
            for key, bound in self.delivered.items():
                _check_value(f"{where}next_move.{key}", record.step,
                             getattr(record.next_move, key), bound, typed=True)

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
            prop = ({"type": "array", "items": {"type": "number"}} if bound.width is not None
                    else {"type": "number"})
            _patch(prop, bound)
            delivered["properties"][key] = {"anyOf": [prop, {"type": "null"}]}
        # next_move: a move, with the same keys and bounds as a delivered move (all required)
        move: dict[str, Any] = {"type": "object", "additionalProperties": False,
                                "required": list(self.delivered), "properties": {}}
        for key, bound in self.delivered.items():
            prop = ({"type": "array", "items": {"type": "number"}} if bound.width is not None
                    else {"type": "number"})
            _patch(prop, bound)
            move["properties"][key] = prop
        props["next_move"] = {"anyOf": [move, {"type": "null"}], "default": None,
                              "description": props["next_move"].get("description", "")}
        schema["description"] = (
            (schema.get("description") or "") + "\n\nBounds come from the building "
            "description: temperatures within "
            f"{TEMPERATURE_RANGE_DEGC[0]:g}..{TEMPERATURE_RANGE_DEGC[1]:g} °C, powers within "
            f"{POWER_LIMIT_MULTIPLE:g}× their plant limit + {POWER_TOLERANCE_KW:g} kW, battery "
            f"energy within 0..capacity ± {E_BAT_TOLERANCE_FRACTION:.0%}; per-zone lists have "
            "the building's zone count. `time_utc` must be the run's start + step·T_s "
            f"(T_s = {self.ts_s} s), else 409.")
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
    if value and (typed or all(type(v) is float for v in value)) and \
            bound.lo <= min(value) and max(value) <= bound.hi:
        return  # the common case, at C speed (floats, and no NaN: the schema refused it)
    for i, v in enumerate(value):
        if not _is_number(v) or not bound.holds(float(v)):
            raise _invalid(f"{field}[{i}]", step,
                           f"= {v!r} lies outside [{bound.lo:g}, {bound.hi:g}]")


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
        else:
            member["minimum"], member["maximum"] = bound.lo, bound.hi
