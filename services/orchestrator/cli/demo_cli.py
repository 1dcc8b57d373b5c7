"""``ems building-demo``: parse and check the arguments, run
:func:`services.orchestrator.building.demo.run_demo`, print its summary as JSON."""

from __future__ import annotations

import json
from dataclasses import asdict
from datetime import timedelta
from pathlib import Path
from typing import Annotated

import typer

from services.orchestrator.building.demo import READY_TIMEOUT_S, run_demo
from shared.boundary.checks import dataset_year_checked
from shared.cli_input import (
    EXIT_USAGE,
    building_checked,
    data_dir_of,
    day_of,
    error_line,
    settings_or_usage_error,
    usage_error,
)
from shared.errors import EmsError
from shared.fieldmap.mapping import PROTOCOLS


def building_demo(
    protocol: Annotated[str, typer.Option(help="modbus | opcua | bacnet")] = "modbus",
    hours: Annotated[float, typer.Option(min=0.5, max=24 * 14, help="simulated hours")] = 24.0,
    speed: Annotated[float, typer.Option(
        help="simulated seconds per wall-clock second (600: a 30-min step every 3 s)")] = 600.0,
    start: Annotated[str, typer.Option(help="first simulated day, YYYY-MM-DD (local)")] = "2023-01-16",
    dataset: Annotated[str, typer.Option(help="boundary data set")] = "synthetic-seed42",
    compare: Annotated[bool, typer.Option(
        help="then run the same period through the SiL loop (S0, twin) and compare")] = False,
    data_dir: Annotated[Path | None, typer.Option("--data-dir",
                                                  help="data directory (default EMS_DATA_DIR)")] = None,
    ready_timeout: Annotated[float, typer.Option(
        min=5, max=3600, help="longest wall wait for one process to be ready [s]; the clock "
                              "starts when all are")] = READY_TIMEOUT_S,
) -> None:
    """Run a building on an accelerated clock: the virtual building (twin FMU behind Modbus TCP,
    OPC UA or BACnet/IP), the gateway and the controller's wall-clock scheduler; print a
    summary."""
    _check_demo_input(protocol, speed, start, hours, data_dir)
    try:
        summary = run_demo(protocol=protocol, hours=hours, speed=speed, day=start,
                           dataset=dataset, compare=compare, data_dir=data_dir,
                           ready_timeout_s=ready_timeout)
    except (RuntimeError, EmsError) as exc:
        error_line(str(exc))
        raise typer.Exit(EXIT_USAGE) from None
    typer.echo(json.dumps(asdict(summary), indent=2))


def _check_demo_input(protocol: str, speed: float, day: str, hours: float,
                      data_dir: Path | None) -> None:
    """What ``ems building-demo`` refuses before it starts a process: one-line usage
    errors for the protocol, the speed, the first day and its years, the data directory,
    the ``EMS_*`` settings and the building description."""
    from shared.settings import ServiceSettings

    if protocol not in PROTOCOLS:
        raise usage_error(f"{protocol!r} is not modbus, opcua or bacnet", "--protocol")
    if not speed > 0:
        raise usage_error(f"{speed:g} is not a speed: simulated seconds per wall second > 0",
                          "--speed")
    first = day_of(day, "--start")
    dataset_year_checked(first.year, "--start")
    dataset_year_checked((first + timedelta(hours=hours)).year, "--hours")
    settings = settings_or_usage_error(ServiceSettings)
    data_dir_of(data_dir, settings)
    building_checked(settings.building_file)


def register(app: typer.Typer) -> None:
    """Add ``ems building-demo`` to the ``ems`` app."""
    app.command("building-demo", help="Run a building on an accelerated clock: virtual "
                "building, gateway and controller; a summary (cycles, degraded cycles, "
                "tracking RMSE, writes).")(building_demo)
