"""``ems vbuilding``: serve the twin as a Modbus TCP, OPC UA or BACnet/IP building on loopback."""

from __future__ import annotations

import asyncio
import json
import logging
import signal
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.twin.field.config import DEFAULT_SPEED, PROTOCOLS, VBuildingSettings
from shared.boundary.checks import dataset_year_checked
from shared.cli_input import (
    EXIT_USAGE,
    building_checked,
    data_dir_of,
    error_line,
    settings_or_usage_error,
    usage_error,
)
from shared.errors import EmsError

if TYPE_CHECKING:
    from services.twin.engine import EngineFactory

log = logging.getLogger("resems.vbuilding")


def build(settings: VBuildingSettings, *, speed: float, host: str = "127.0.0.1",
          mapping_out: Path | None = None, clock: object | None = None,
          opcua_security: object | None = None,
          gateway_pki: tuple[Path, Path] | None = None) -> object:
    """The :class:`VirtualBuilding` of ``settings`` (plant, PLC, field server, clock);
    ``opcua_security`` (:class:`~services.twin.field.fieldservers.OpcuaServerSecurity`): its
    secure endpoint, the mapping written for the gateway then asks for the same mode, pins
    the building's certificate and names ``gateway_pki`` (certificate, key) as the client's."""
    from services.twin.boundary import StoreBoundarySource
    from services.twin.field.config import (
        accelerated,
        default_start_utc,
        mapping_for,
        write_mapping,
    )
    from services.twin.field.plant import VirtualPlant
    from services.twin.field.runner import VirtualBuilding
    from shared.building import load_building
    from shared.clock import ClockSettings, SiteClock

    building = load_building(settings.building_file)
    start = settings.vbuilding_start_utc or default_start_utc(building, settings.vbuilding_year)
    base_mapping = mapping_for(settings, building)   # a bad file fails before the plant loads
    data_dir = Path(settings.data_dir).resolve()
    factory: EngineFactory
    if settings.vbuilding_engine == "fake":
        from services.twin.fake import fake_engine_factory

        factory, kind = fake_engine_factory, "fake"
    else:
        from services.twin.fmu_model import FmuEngineFactory

        factory, kind = FmuEngineFactory(data_dir / "twin" / "fmu"), "fmu"
    plant = VirtualPlant(building, factory, StoreBoundarySource(data_dir, building),
                         dataset=settings.vbuilding_dataset, year=settings.vbuilding_year,
                         start_utc=start, seed=settings.vbuilding_seed,
                         sensor_noise_sigma_k=settings.vbuilding_sensor_noise_sigma_k,
                         engine_kind=kind)
    # the clock starts once the plant is loaded (a synthetic data set may be built first)
    cs = ClockSettings()
    anchor = False
    if clock is None:
        if cs.clock_wall_epoch_utc is not None or cs.clock_start_file is not None:
            clock = cs.clock()
        else:   # the data set's time, from now on (speed 1: a real-time virtual building)
            clock, anchor = SiteClock.accelerated(speed, start), True
    assert isinstance(clock, SiteClock)
    mapping = accelerated(base_mapping, port=settings.vbuilding_port, speed=clock.speed,
                          host=host)
    if opcua_security is not None:
        from services.twin.field.fieldservers import OpcuaServerSecurity
        from shared.fieldmap.mapping import parse_mapping

        assert isinstance(opcua_security, OpcuaServerSecurity) and gateway_pki is not None
        data = mapping.model_dump(mode="json", by_alias=True, exclude_none=True)
        data["devices"][0].update(security_mode=opcua_security.mode.value,
                                  server_certificate=str(opcua_security.certificate.resolve()),
                                  certificate=str(gateway_pki[0].resolve()),
                                  private_key=str(gateway_pki[1].resolve()))
        mapping = parse_mapping(data)
    if mapping_out is not None:
        write_mapping(mapping, mapping_out)
    return VirtualBuilding(mapping, plant, clock, host=host,
                           io_period_s=settings.vbuilding_io_period_s,
                           watchdog_s=settings.vbuilding_watchdog_s, anchor_clock=anchor,
                           opcua_security=opcua_security)


async def serve(vb: object, control_port: int | None, host: str = "127.0.0.1") -> None:
    """Run the virtual building (and its control API) until it is shut down or signalled."""
    import uvicorn

    from services.twin.field.app import create_control_app
    from services.twin.field.runner import VirtualBuilding

    assert isinstance(vb, VirtualBuilding)
    await vb.start()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, vb.shutdown)
    web = None
    if control_port is not None:
        config = uvicorn.Config(create_control_app(vb), host=host, port=control_port,
                                log_level="warning", access_log=False, lifespan="off")
        web = uvicorn.Server(config)
        # _serve, not serve: uvicorn's serve() would take over SIGINT/SIGTERM from this loop
        web_task = asyncio.create_task(web._serve())
    try:
        await vb.run()
    finally:
        if web is not None:
            web.should_exit = True
            await web_task


_OPTION_OF = {"vbuilding_port": "--port", "vbuilding_control_port": "--control-port",
              "vbuilding_mapping_file": "--mapping", "vbuilding_dataset": "--dataset",
              "vbuilding_year": "--year", "vbuilding_engine": "--engine",
              "vbuilding_start_utc": "--start"}


def vbuilding(
    protocol: Annotated[str, typer.Option(help="modbus | opcua | bacnet")] = "modbus",
    speed: Annotated[float, typer.Option(
        help="simulated seconds per wall-clock second (900: one 30-min step every 2 s; "
             "1: real time); ignored when EMS_CLOCK_* give the clock")] = DEFAULT_SPEED,
    port: Annotated[int | None, typer.Option(help="field server port (default the mapping's)")] = None,
    control_port: Annotated[int | None, typer.Option(
        help="port of the control API (GET /state, POST /fault); default none")] = None,
    mapping: Annotated[Path | None, typer.Option(
        help="point-mapping file to serve (default the shipped example of the protocol)")] = None,
    mapping_out: Annotated[Path | None, typer.Option(
        help="write the mapping a gateway should use for this building (port, accelerated "
             "timing) to this file")] = None,
    state_file: Annotated[Path | None, typer.Option(
        help="write ports, mapping file and the EMS_CLOCK_* settings here (JSON) once serving")] = None,
    dataset: Annotated[str | None, typer.Option(help="boundary data set")] = None,
    year: Annotated[int | None, typer.Option(help="year of the data set")] = None,
    start: Annotated[str | None, typer.Option(
        help="simulated time of step 0, ISO 8601 (default 1 January of the year, local)")] = None,
    engine: Annotated[str | None, typer.Option(help="fmu | fake")] = None,
    data_dir: Annotated[Path | None, typer.Option("--data-dir", help="data directory")] = None,
    opcua_security: Annotated[str, typer.Option(
        help="OPC UA message security: none | sign | sign_and_encrypt (Basic256Sha256; the "
             "only endpoint offered)")] = "none",
    opcua_cert: Annotated[Path | None, typer.Option(
        help="the OPC UA server's certificate (DER or PEM); default one made in "
             "<data dir>/vbuilding/opcua-pki")] = None,
    opcua_key: Annotated[Path | None, typer.Option(
        help="the OPC UA server's private key (PEM), with --opcua-cert")] = None,
) -> None:
    """Serve the twin FMU as a building: a Modbus TCP, OPC UA or BACnet/IP server on loopback,
    with a simulated PLC (watchdog → local thermostat) and fault injection (see its README)."""
    from services.twin.field.runner import VirtualBuilding

    if protocol not in PROTOCOLS:
        raise usage_error(f"{protocol!r} is not modbus, opcua or bacnet", "--protocol")
    if not speed > 0:
        raise usage_error(f"{speed:g} is not a speed: simulated seconds per wall second > 0",
                          "--speed")
    modes = ("none", "sign", "sign_and_encrypt")
    if opcua_security not in modes:
        raise usage_error(f"{opcua_security!r} is not none, sign or sign_and_encrypt",
                          "--opcua-security")
    if opcua_security != "none" and protocol != "opcua":
        raise usage_error(f"message security is OPC UA's, not {protocol}'s", "--opcua-security")
    if (opcua_cert is None) != (opcua_key is None):
        raise usage_error("a certificate goes with its private key: give both or neither",
                          "--opcua-cert/--opcua-key")
    if opcua_cert is not None and opcua_security == "none":
        raise usage_error("a certificate is for a secure endpoint: add --opcua-security "
                          "sign or sign_and_encrypt", "--opcua-cert")
    updates: dict[str, object] = {"vbuilding_protocol": protocol}
    for key, value in (("vbuilding_port", port), ("vbuilding_control_port", control_port),
                       ("vbuilding_mapping_file", mapping), ("vbuilding_dataset", dataset),
                       ("vbuilding_year", year), ("vbuilding_engine", engine)):
        if value is not None:
            updates[key] = value
    if start is not None:
        try:
            updates["vbuilding_start_utc"] = datetime.fromisoformat(start.replace("Z", "+00:00"))
        except ValueError:
            raise usage_error(f"{start!r} is not ISO 8601", "--start") from None
    # settings, data directory, year and building are checked before the plant loads
    settings = settings_or_usage_error(VBuildingSettings, _OPTION_OF, **updates)
    settings = settings.model_copy(update={"data_dir": data_dir_of(data_dir, settings)})
    dataset_year_checked(settings.vbuilding_year, "--year")
    building_checked(settings.building_file)
    try:
        security, gateway_pki = None, None
        if opcua_security != "none":
            security, gateway_pki = _opcua_security(opcua_security, opcua_cert, opcua_key,
                                                    Path(settings.data_dir))
        vb = build(settings, speed=speed, mapping_out=mapping_out, opcua_security=security,
                   gateway_pki=gateway_pki)
    except (ValueError, OSError, EmsError) as exc:
        error_line(str(exc))
        raise typer.Exit(EXIT_USAGE) from None
    assert isinstance(vb, VirtualBuilding)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

    async def main() -> None:
        task = asyncio.create_task(serve(vb, settings.vbuilding_control_port))
        started = asyncio.create_task(vb.started.wait())
        await asyncio.wait([task, started], return_when=asyncio.FIRST_COMPLETED)
        if task.done():
            await task   # failed to start: its error
            return
        clock_env = vb.clock.settings().environment()   # anchored when serving began
        info = {"protocol": protocol, "port": vb.device.port, "host": "127.0.0.1",
                "control_port": settings.vbuilding_control_port,
                "mapping_file": str(mapping_out) if mapping_out else None,
                "start_utc": vb.start_utc.isoformat(), "clock_env": clock_env,
                "started_utc": datetime.now(UTC).isoformat()}
        if state_file is not None:
            tmp = state_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(info, indent=2))
            tmp.replace(state_file)
        typer.echo(json.dumps(info))
        await task

    asyncio.run(main())


def _opcua_security(mode: str, cert: Path | None, key: Path | None,
                    data_dir: Path) -> tuple[object, tuple[Path, Path]]:
    """The secure endpoint's settings (its certificate and key as given, or made once in
    ``<data_dir>/vbuilding/opcua-pki``) and the gateway's client pair, made there too."""
    from services.twin.field.fieldservers import OpcuaServerSecurity, make_certificate
    from shared.fieldmap.mapping import OpcuaSecurityMode

    pki = data_dir.resolve() / "vbuilding" / "opcua-pki"
    if cert is None or key is None:
        cert, key = asyncio.run(make_certificate(pki, "vbuilding"))
    client = asyncio.run(make_certificate(pki, "gateway", client=True))
    return OpcuaServerSecurity(OpcuaSecurityMode(mode), cert, key), client


def register(app: typer.Typer) -> None:
    """Add ``ems vbuilding`` to the ``ems`` app."""
    app.command(help="Serve the twin as a virtual building over Modbus TCP, OPC UA or BACnet/IP "
                     "(a PLC with watchdog and local thermostat; fault injection).")(vbuilding)
