"""Draft mapping files (issue 29 item 3): what ``ems gateway discover`` writes.

A draft is a mapping file in the format of :mod:`shared.fieldmap.mapping` — ``devices`` and the
``points`` discovery could match to the gateway API by name — plus a top-level ``draft:`` block
while it is not complete: ``unmapped`` (every API point the controller needs that nothing maps
yet) and ``found`` (what the device offers that matched no API point: BACnet objects, OPC UA
variables, Modbus registers with their raw values). The engineer maps the rest and deletes the
block; until then :func:`draft_problem` makes ``mapping check`` (and the gateway) refuse the
file with one clear message rather than a list of schema errors.

Names match when they are equal after :func:`name_key` (case, and ``[`` ``]`` ``.`` ``/``
``-`` spelled as ``_``): ``theta_degc[hall_a]``, ``THETA_DEGC.HALL_A`` and
``theta_degc/hall_a`` are the same point. Units are converted to the API's with ``pint``
(:func:`scale_offset`): a device in °F, K, W or MW gets the scale and offset that turn its raw
value into °C or kW.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import Any

import yaml

from shared.building import Building
from shared.fieldmap.mapping import (
    DRAFT_KEY,
    OPTIONAL_SETPOINTS,
    PointKind,
    measurement_names,
    setpoint_bounds,
)

# the parser refuses a draft (shared.fieldmap.mapping.parse_mapping): the rule lives there
from shared.fieldmap.mapping import draft_problem as draft_problem
from shared.fieldmap.mapping import without_draft as without_draft

SIGNALS = {"heartbeat": PointKind.heartbeat, "enable": PointKind.enable,
           "alive_counter": PointKind.alive_counter}
"""The gateway's own signals, matched by these names."""


def name_key(name: str) -> str:
    """A name as it is compared: lower case, runs of separators as one ``_``."""
    return re.sub(r"[^a-z0-9]+", "_", name.strip().lower()).strip("_")


def api_unit(point_id: str) -> str:
    """The API's unit of a point (``degC``, ``kWh``, ``kW``; the signals have none)."""
    if point_id in SIGNALS:
        return ""
    base = point_id.removeprefix("delivered.").split("[")[0]
    return {"degc": "degC", "kwh": "kWh", "kw": "kW"}.get(base.rsplit("_", 1)[-1], "")


class ApiPoints:
    """The points of the gateway API for a building, by kind, and a name index."""

    def __init__(self, building: Building) -> None:
        required, delivered = measurement_names(building)
        self.required = required
        self.delivered = delivered
        self.setpoints = setpoint_bounds(building)
        kinds: dict[str, PointKind] = {n: PointKind.measurement for n in required + delivered}
        kinds |= {n: PointKind.setpoint for n in self.setpoints}
        kinds |= SIGNALS
        self.kind = kinds
        self._by_key = {name_key(n): n for n in kinds}

    def match(self, name: str) -> str | None:
        """The API point a device's name stands for, or None."""
        return self._by_key.get(name_key(name))

    def needed(self) -> list[str]:
        """What a complete mapping maps: the required measurements and set-points."""
        return self.required + [n for n in self.setpoints if n not in OPTIONAL_SETPOINTS]

    def all(self) -> list[str]:
        return list(self.kind)


# --- units -------------------------------------------------------------------------------------
#: BACnet engineering units and OPC UA (UNECE code or display name) → pint unit
UNIT_ALIASES: dict[str, str] = {
    "degreescelsius": "degC", "degreesfahrenheit": "degF", "degreeskelvin": "kelvin",
    "kelvin": "kelvin", "watts": "watt", "kilowatts": "kilowatt", "megawatts": "megawatt",
    "watthours": "watt_hour", "kilowatthours": "kilowatt_hour",
    "megawatthours": "megawatt_hour", "kilojoules": "kilojoule", "megajoules": "megajoule",
    "percent": "percent",
    # UNECE Rec. 20 codes (OPC UA EUInformation.UnitId is their number; the text is here)
    "cel": "degC", "fah": "degF", "kel": "kelvin", "wtt": "watt", "kwt": "kilowatt",
    "maw": "megawatt", "whr": "watt_hour", "kwh": "kilowatt_hour", "mwh": "megawatt_hour",
    # display names
    "°c": "degC", "degc": "degC", "°f": "degF", "degf": "degF", "k": "kelvin", "w": "watt",
    "kw": "kilowatt", "mw": "megawatt", "wh": "watt_hour",
}
API_PINT = {"degC": "degC", "kW": "kilowatt", "kWh": "kilowatt_hour"}


@cache
def _ureg() -> Any:
    import pint

    return pint.UnitRegistry()


def pint_unit(device_unit: str) -> str | None:
    """A device's unit name (BACnet's ``degreesCelsius``, OPC UA's ``°C`` or ``KWT``) as pint's,
    None when it is not known here."""
    key = re.sub(r"[\s_-]+", "", device_unit.strip().lower())
    return UNIT_ALIASES.get(key)


def scale_offset(device_unit: str | None, api: str) -> tuple[float, float] | None:
    """``(scale, offset)`` with API value = device value × scale + offset, or None when the
    device's unit is unknown or not convertible to ``api`` (then the draft says so)."""
    if not device_unit or api not in API_PINT:
        return None
    src = pint_unit(device_unit)
    if src is None:
        return None
    ureg = _ureg()
    try:
        zero = ureg.Quantity(0.0, src).to(API_PINT[api]).magnitude
        one = ureg.Quantity(1.0, src).to(API_PINT[api]).magnitude
    except Exception:   # pint's DimensionalityError and friends: not this quantity
        return None
    scale = float(one - zero)
    return round(scale, 12), round(float(zero), 12)


# --- the draft file ------------------------------------------------------------------------------
def document(devices: list[dict[str, Any]], points: list[dict[str, Any]], api: ApiPoints,
             building: Building, *, source: str,
             found: list[dict[str, Any]]) -> tuple[dict[str, Any], list[str], list[str]]:
    """The draft's data, the needed points still unmapped and the optional ones unmapped."""
    mapped = {p["id"] for p in points}
    unmapped = [n for n in api.needed() if n not in mapped]
    optional = [n for n in api.all() if n not in mapped and n not in unmapped]
    data: dict[str, Any] = {"version": 1, "building": building.name,
                            "control_cycle_s": building.ocp.ts_s, "devices": devices,
                            "points": points}
    if unmapped:
        data[DRAFT_KEY] = {"source": source, "unmapped": unmapped, "found": found}
    return data, unmapped, optional


def draft_text(data: dict[str, Any], optional: list[str], *, source: str,
               found: list[dict[str, Any]], notes: list[str] | None = None) -> str:
    head = [f"# drafted by `{source}`",
            "# Review before use: units and scales converted from what the device reported;",
            "# set-point limits are the plant's bounds, fallbacks a proposal; add valid_range.",
            "# Check with `ems gateway check FILE`, then `ems gateway commission FILE`."]
    if notes:
        head.append("# Notes:")
        head += [f"#   {n}" for n in notes]
    if optional:
        head.append("# Optional API points not mapped (map them if the site has them):")
        head += [f"#   {n}" for n in optional]
    if DRAFT_KEY not in data and found:
        head.append("# Found on the device and matched to no API point:")
        head += [f"#   {yaml.safe_dump(f, default_flow_style=True, width=1000).strip()}"
                 for f in found]
    body = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100,
                          allow_unicode=True)
    return "\n".join(head) + "\n" + body


def write_draft(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
