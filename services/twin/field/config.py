"""Settings of the virtual building and the mapping it serves (``ems vbuilding``)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field

from shared.building import Building
from shared.fieldmap.mapping import PROTOCOLS, GatewayMapping, PointKind, parse_mapping
from shared.settings import ServiceSettings

DEFAULT_SPEED = 900.0
"""Simulated seconds per wall-clock second by default: one 30-minute step every 2 s."""


class VBuildingSettings(ServiceSettings):
    """``EMS_VBUILDING_*`` (and the common ``EMS_DATA_DIR``, ``EMS_BUILDING_FILE``)."""

    vbuilding_protocol: Literal["modbus", "opcua", "bacnet"] = "modbus"
    vbuilding_mapping_file: Path | None = Field(
        default=None, description="the point mapping to serve; default the shipped example "
                                  "for the protocol (shared/data/gateway-points.<protocol>.yaml)")
    vbuilding_port: int | None = Field(default=None, ge=1, le=65535,
                                       description="field server port (default the mapping's)")
    vbuilding_control_port: int | None = Field(
        default=None, ge=1, le=65535, description="port of the control API (faults, state); "
                                                  "None: no control API")
    vbuilding_dataset: str = Field(default="synthetic-seed42",
                                   description="boundary data set (built on first use)")
    vbuilding_year: int = Field(default=2023, ge=1990, le=2100)
    vbuilding_start_utc: datetime | None = Field(
        default=None, description="simulated time of step 0; default 1 January of the year, "
                                  "00:00 local")
    vbuilding_seed: int = Field(default=42, ge=0, description="sensor-noise seed")
    vbuilding_sensor_noise_sigma_k: float | None = Field(
        default=None, ge=0, le=5, description="sensor noise σ [K]; None: the description's")
    vbuilding_engine: Literal["fmu", "fake"] = Field(
        default="fmu", description="fmu: the twin FMU; fake: the pure-Python fake twin")
    vbuilding_io_period_s: float = Field(default=0.05, gt=0, le=5,
                                         description="PLC I/O scan and alive counter [s, wall]")
    vbuilding_watchdog_s: float | None = Field(
        default=None, gt=0, description="heartbeat watchdog [s, wall]; default 3 heartbeat "
                                        "periods of the mapping")


def accelerated(mapping: GatewayMapping, *, port: int | None, speed: float,
                host: str = "127.0.0.1") -> GatewayMapping:
    """The mapping as a gateway in front of this virtual building uses it.

    The device moves to ``host:port``; on an accelerated clock (``speed`` > 1) the durations,
    which a gateway counts in wall-clock seconds, shrink with the cycle: ``control_cycle_s``
    becomes one wall-clock step (so leases stay 1.5 cycles), the scan period at most a tenth
    of it, the heartbeat period at most a quarter, and the alive counter's staleness at most
    two steps.
    """
    data: dict[str, Any] = mapping.model_dump(mode="json", by_alias=True, exclude_none=True)
    for dev in data["devices"]:
        p = port or dev["port"]
        old = f"{dev['host']}:{dev['port']}"
        dev["host"], dev["port"] = host, p
        if "endpoint" in dev:
            dev["endpoint"] = dev["endpoint"].replace(old, f"{host}:{p}")
    if speed > 1.0:
        if mapping.control_cycle_s is None:
            raise ValueError("accelerate a mapping checked against its building "
                             "(control_cycle_s set)")
        cycle = mapping.control_cycle_s / speed
        data["control_cycle_s"] = cycle
        data["heartbeat_period_s"] = min(mapping.heartbeat_period_s, cycle / 4)
        for dev in data["devices"]:
            dev["scan_period_s"] = min(dev["scan_period_s"], cycle / 10)
            dev["timeout_s"] = min(dev["timeout_s"], max(cycle / 4, 0.1))
        for pt in data["points"]:
            if pt["kind"] == PointKind.alive_counter.value and "stale_after_s" in pt:
                pt["stale_after_s"] = min(pt["stale_after_s"], 2 * cycle)
    return parse_mapping(data)


def write_mapping(mapping: GatewayMapping, path: Path) -> Path:
    """Write a mapping file (YAML) the gateway can load."""
    data = mapping.model_dump(mode="json", by_alias=True, exclude_none=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("# written by ems vbuilding: the mapping of the virtual building it serves\n"
                    + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100))
    return path


def mapping_for(settings: VBuildingSettings, building: Building) -> GatewayMapping:
    from shared.fieldmap.examples import load_example
    from shared.fieldmap.mapping import load_mapping

    if settings.vbuilding_mapping_file is not None:
        return load_mapping(settings.vbuilding_mapping_file, building)
    return load_example(PROTOCOLS[settings.vbuilding_protocol], building)


def default_start_utc(building: Building, year: int) -> datetime:
    import pandas as pd

    return pd.Timestamp(f"{year}-01-01", tz=building.site.timezone).tz_convert("UTC").to_pydatetime()
