"""``ems gateway``: check a mapping file, discover a site's points into a draft, commission it.

* ``ems gateway check FILE`` — ``python -m services.gateway.mapping check`` (a draft is named
  as one).
* ``ems gateway discover bacnet|opcua|modbus …`` — :mod:`services.gateway.discover`, a draft
  mapping on ``--out`` (stdout without it), progress on stderr.
* ``ems gateway commission FILE`` — :mod:`services.gateway.commission`, a table (or
  ``--json``); exit 1 when a point fails, 2 for a refused file or option.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from shared.cli_input import EXIT_USAGE, building_checked, error_line, usage_error

gateway = typer.Typer(no_args_is_help=True, help="Check, discover and commission a site's "
                      "point mapping (the gateway's field side).")
discover = typer.Typer(no_args_is_help=True, help="Ask the field what it has and draft a "
                       "mapping file from it (BACnet/IP, OPC UA, Modbus TCP).")
gateway.add_typer(discover, name="discover")

BuildingOpt = Annotated[Path | None, typer.Option(
    help="building description (default EMS_BUILDING_FILE, else the shipped one)")]
OutOpt = Annotated[Path | None, typer.Option(help="write the draft here (default: stdout)")]


def _progress(message: str) -> None:
    print(f"discover: {message}", file=sys.stderr, flush=True)


def _building(path: Path | None) -> Any:
    return building_checked(path if path is not None else os.environ.get("EMS_BUILDING_FILE"),
                            "--building" if path is not None else "EMS_BUILDING_FILE")


def _finish(result: Any, building: Any, out: Path | None) -> None:
    from shared.fieldmap.draft import ApiPoints, document, draft_text, write_draft

    data, unmapped, optional = document(result.devices, result.points, ApiPoints(building),
                                        building, source=result.source, found=result.found)
    text = draft_text(data, optional, source=result.source, found=result.found,
                      notes=result.all_notes())
    if out is None:
        sys.stdout.write(text)
    else:
        write_draft(out, text)
    where = str(out) if out is not None else "stdout"
    state = f"a draft: {len(unmapped)} needed API point(s) still unmapped" if unmapped else \
        "complete: every point the controller needs is mapped (review it)"
    _progress(f"{len(result.points)} point(s) mapped, {len(result.found)} other(s) found; "
              f"{where} is {state}")


def _run(coro: Any, bound_s: float) -> Any:
    from services.gateway.discover import DiscoveryError

    async def bounded() -> Any:
        async with asyncio.timeout(bound_s):
            return await coro

    try:
        return asyncio.run(bounded())
    except DiscoveryError as exc:
        error_line(str(exc))
        raise typer.Exit(1) from None
    except TimeoutError:
        error_line(f"discovery did not finish within {bound_s:g} s (--max-time)")
        raise typer.Exit(1) from None


def _positive(value: float, hint: str) -> float:
    if not (value > 0 and value <= 3600):
        raise usage_error(f"{value:g} is not a time in seconds (0 < s ≤ 3600)", hint)
    return value


@discover.command("bacnet")
def discover_bacnet(
    network: Annotated[str | None, typer.Option(
        help="the local interface ADDR/MASK the Who-Is is broadcast on (e.g. "
             "192.168.1.20/24)")] = None,
    address: Annotated[str | None, typer.Option(
        help="a device's HOST:PORT: a directed Who-Is to it instead of a broadcast")] = None,
    device_instance: Annotated[int | None, typer.Option(
        help="only this device instance")] = None,
    local_port: Annotated[int | None, typer.Option(
        help="the local UDP port (default 47808 for a broadcast, any free one for "
             "--address)")] = None,
    out: OutOpt = None,
    building: BuildingOpt = None,
    timeout: Annotated[float, typer.Option(help="per request [s]")] = 1.0,
    who_is_time: Annotated[float, typer.Option(help="how long I-Am answers are "
                                               "collected [s]")] = 3.0,
    max_time: Annotated[float, typer.Option(help="the whole discovery at most [s]")] = 120.0,
) -> None:
    """Who-Is / I-Am, then each device's object list (names, units, present values)."""
    import ipaddress

    from services.gateway.discover import discover_bacnet as run

    if address is not None:
        host, _, port = address.rpartition(":")
        try:
            ipaddress.IPv4Address(host)
            ok = 1 <= int(port) <= 65535
        except ValueError:
            ok = False
        if not ok:
            raise usage_error(f"{address!r} is not an IPv4 address and UDP port HOST:PORT",
                              "--address")
    if network is not None:
        try:
            ipaddress.IPv4Interface(network)
        except ValueError:
            raise usage_error(f"{network!r} is not an interface ADDR/MASK", "--network") from None
        if "/" not in network:
            raise usage_error(f"{network!r}: give the mask too (ADDR/MASK)", "--network")
    if device_instance is not None and not 0 <= device_instance <= 4194302:
        raise usage_error(f"{device_instance} is not a device instance (0–4194302)",
                          "--device-instance")
    b = _building(building)
    result = _run(run(b, address=address, network=network, device_instance=device_instance,
                      local_port=local_port, timeout_s=_positive(timeout, "--timeout"),
                      who_is_s=_positive(who_is_time, "--who-is-time"), progress=_progress),
                  _positive(max_time, "--max-time"))
    _finish(result, b, out)


@discover.command("opcua")
def discover_opcua(
    endpoint: Annotated[str, typer.Argument(help="opc.tcp://host:port/path")],
    out: OutOpt = None,
    building: BuildingOpt = None,
    security_mode: Annotated[str, typer.Option(
        help="none | sign | sign_and_encrypt")] = "none",
    security_policy: Annotated[str, typer.Option(
        help="Basic256Sha256 | Aes128Sha256RsaOaep | Aes256Sha256RsaPss")] = "Basic256Sha256",
    certificate: Annotated[Path | None, typer.Option(
        help="client certificate (DER or PEM), for sign / sign_and_encrypt")] = None,
    private_key: Annotated[Path | None, typer.Option(help="client private key (PEM)")] = None,
    server_certificate: Annotated[Path | None, typer.Option(
        help="the server's certificate to pin")] = None,
    timeout: Annotated[float, typer.Option(help="per request [s]")] = 2.0,
    max_time: Annotated[float, typer.Option(help="the whole discovery at most [s]")] = 120.0,
) -> None:
    """Browse the address space: variables with data types and engineering units."""
    from services.gateway.discover import discover_opcua as run

    if not endpoint.startswith("opc.tcp://"):
        raise usage_error(f"{endpoint!r} is not an OPC UA endpoint opc.tcp://host:port/…",
                          "ENDPOINT")
    if security_mode not in ("none", "sign", "sign_and_encrypt"):
        raise usage_error(f"{security_mode!r} is not none, sign or sign_and_encrypt",
                          "--security-mode")
    if security_policy not in ("Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss"):
        raise usage_error(f"{security_policy!r} is not a security policy of the gateway",
                          "--security-policy")
    security: dict[str, Any] | None = None
    if security_mode != "none":
        for hint, path in (("--certificate", certificate), ("--private-key", private_key),
                           ("--server-certificate", server_certificate)):
            if path is None and hint != "--server-certificate":
                raise usage_error(f"security mode {security_mode} needs {hint}", hint)
            if path is not None and not path.is_file():
                raise usage_error(f"{path}: no such file", hint)
        security = {"security_mode": security_mode, "security_policy": security_policy,
                    "certificate": str(certificate), "private_key": str(private_key),
                    "server_certificate": None if server_certificate is None
                    else str(server_certificate)}
    b = _building(building)
    result = _run(run(b, endpoint, timeout_s=_positive(timeout, "--timeout"),
                      progress=_progress, security=security), _positive(max_time, "--max-time"))
    _finish(result, b, out)


@discover.command("modbus")
def discover_modbus(
    target: Annotated[str, typer.Argument(help="HOST[:PORT] (port 502 by default)")],
    device_id: Annotated[int, typer.Option(help="the Modbus unit (device) id")] = 1,
    input_range: Annotated[str | None, typer.Option("--input", help="input registers "
                                                    "FIRST-LAST, e.g. 0-99")] = None,
    holding: Annotated[str | None, typer.Option(help="holding registers FIRST-LAST")] = None,
    coil: Annotated[str | None, typer.Option(help="coils FIRST-LAST")] = None,
    discrete: Annotated[str | None, typer.Option(help="discrete inputs FIRST-LAST")] = None,
    out: OutOpt = None,
    building: BuildingOpt = None,
    timeout: Annotated[float, typer.Option(help="per request [s]")] = 1.0,
    max_time: Annotated[float, typer.Option(help="the whole scan at most [s]")] = 120.0,
) -> None:
    """Scan register ranges: what answers and its raw value, for the engineer to name."""
    from services.gateway.discover import discover_modbus as run
    from services.gateway.discover import parse_range

    host, _, port_text = target.partition(":")
    try:
        port = int(port_text) if port_text else 502
    except ValueError:
        port = 0
    if not host or not 1 <= port <= 65535:
        raise usage_error(f"{target!r} is not HOST[:PORT]", "HOST[:PORT]")
    if not 0 <= device_id <= 255:
        raise usage_error(f"{device_id} is not a unit id (0–255)", "--device-id")
    ranges = {}
    for table, text in (("input", input_range), ("holding", holding), ("coil", coil),
                        ("discrete", discrete)):
        if text is not None:
            try:
                ranges[table] = parse_range(text, f"--{table}")
            except ValueError as exc:
                raise usage_error(str(exc), f"--{table}") from None
    if not ranges:
        raise usage_error("give at least one range to scan (--input 0-99, --holding 0-99, …)",
                          "--input")
    b = _building(building)
    result = _run(run(b, host, port, unit_id=device_id, ranges=ranges,
                      timeout_s=_positive(timeout, "--timeout"), progress=_progress),
                  _positive(max_time, "--max-time"))
    _finish(result, b, out)


@gateway.command("check")
def check(
    file: Annotated[Path, typer.Argument(help="the mapping file")],
    building: BuildingOpt = None,
) -> None:
    """Validate a mapping file against the building (exit 2 with every problem)."""
    from shared.fieldmap.mapping import main

    args = ["check", str(file)] + (["--building", str(building)] if building else [])
    raise typer.Exit(main(args))


def _values(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, text = item.partition("=")
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not sep or not name or not math.isfinite(value):
            raise usage_error(f"{item!r} is not POINT=VALUE with a finite number", "--value")
        out[name] = value
    return out


@gateway.command("commission")
def commission_cmd(
    file: Annotated[Path, typer.Argument(help="the site's mapping file")],
    write_test: Annotated[bool, typer.Option(
        "--write-test", help="write each set-point's current value (or --value) back and "
                             "confirm the read-back")] = False,
    point: Annotated[list[str] | None, typer.Option(
        help="only this point (repeatable)")] = None,
    value: Annotated[list[str] | None, typer.Option(
        help="POINT=VALUE: the write test's value for a set-point (within its limits; "
             "the value before is written back)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON, not a table")] = False,
    building: BuildingOpt = None,
) -> None:
    """Read every mapped point live and judge it; exit 1 when a point fails."""
    from services.gateway.commission import commission
    from shared.fieldmap.mapping import MappingError, PointKind, load_mapping

    b = _building(building)
    try:
        mapping = load_mapping(file, b, check_files=True)
    except MappingError as exc:
        for problem in exc.problems:
            error_line(f"{file}: {problem}")
        raise typer.Exit(EXIT_USAGE) from None
    ids = {p.id for p in mapping.points}
    for pid in point or []:
        if pid not in ids:
            raise usage_error(f"{pid!r} is not a point of {file}", "--point")
    values = _values(value or [])
    for pid, v in values.items():
        if pid not in ids or mapping.point(pid).kind is not PointKind.setpoint:
            raise usage_error(f"{pid!r} is not a set-point of {file}", "--value")
        lo, hi = mapping.point(pid).limits or (v, v)
        if not lo <= v <= hi:
            raise usage_error(f"{pid}={v:g} is outside its limits [{lo:g}, {hi:g}]", "--value")
    if values and not write_test:
        raise usage_error("--value is the write test's value: give --write-test too", "--value")
    if point and values:
        missing = [pid for pid in values if pid not in point]
        if missing:
            raise usage_error(f"{missing[0]!r} has a --value but is not among --point", "--value")
    entries: list[Any] = []
    checks = asyncio.run(commission(mapping, b, points=point, write_test=write_test,
                                    values=values, audit=entries.append,
                                    progress=lambda m: print(f"commission: {m}", file=sys.stderr,
                                                             flush=True)))
    audit_note = _send_audit(entries, b) if write_test else None
    failed = [c for c in checks if not c.ok]
    if as_json:
        print(json.dumps({"ok": not failed and not (audit_note or "").startswith("audit failed"),
                          "file": str(file), "points": [c.as_json() for c in checks],
                          "audit": audit_note}, indent=2, allow_nan=False,
                         default=lambda o: None))
    else:
        _table(checks, file)
        if audit_note:
            print(audit_note)
    for c in failed:
        error_line(f"{c.point}: {c.quality}" + (f" — {c.error}" if c.error else "") +
                   (f"; write test: {c.write.error}" if c.write and c.write.error else ""),
                   prefix="commission: failed")
    if failed or (audit_note or "").startswith("audit failed"):
        raise typer.Exit(1)


def _send_audit(entries: list[Any], building: Any) -> str:
    """Record the write test's writes in the gateway's audit trail (the datastore), if the
    gateway's datastore is configured (``EMS_DATASTORE_URL``)."""
    if not entries:
        return "audit: nothing was written"
    from services.gateway.audit import to_record
    from services.gateway.settings import GatewaySettings
    from shared.cli_input import settings_or_usage_error
    from shared.clients.datastore import DatastoreClient

    settings = settings_or_usage_error(GatewaySettings)
    if "EMS_DATASTORE_URL" not in os.environ or not settings.gateway_audit_to_datastore:
        return (f"audit: not recorded — the gateway's datastore is not configured "
                f"(EMS_DATASTORE_URL); {len(entries)} write(s) made")
    name = settings.gateway_audit_id or building.name
    try:
        client = DatastoreClient(settings.datastore_url, token=settings.client_token(),
                                 timeout_s=10.0, tls=settings.client_tls())
        try:
            client.write_audit([to_record(e, name) for e in entries])
        finally:
            client.close()
    except Exception as exc:   # the writes were made: say that they are not recorded
        return f"audit failed: {len(entries)} write(s) not recorded: {exc}"
    return f"audit: {len(entries)} write(s) recorded in the datastore as gateway {name!r}"


def _num(v: float | None) -> str:
    return "—" if v is None else f"{v:.6g}"


def _table(checks: list[Any], file: Path) -> None:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    t = Table(title=f"commissioning {file}")
    longest = max((len(c.point) for c in checks), default=5)
    t.add_column("point", no_wrap=True, min_width=longest)   # a point's name is never cut
    t.add_column("device", no_wrap=True, min_width=max((len(c.device) for c in checks), default=6))
    for col in ("kind", "reachable", "raw", "value", "unit", "quality",
                "valid range", "building bounds", "write test"):
        t.add_column(col)

    def rng(r: Any) -> str:
        return "—" if r is None else f"[{_num(r[0])}, {_num(r[1])}]".replace("inf", "∞")

    for c in checks:
        w = "—"
        if c.write is not None:
            w = ("ok" if c.write.confirmed and c.write.restored is not False else "FAILED") + \
                (f" {_num(c.write.requested)}→{_num(c.write.readback)}"
                 if c.write.readback is not None else "")
        cells = (c.point, c.device, c.kind, "yes" if c.reachable else "no", _num(c.raw),
                 _num(c.value), c.unit, c.quality, rng(c.valid_range), rng(c.bounds), w)
        t.add_row(*(Text(cell) for cell in cells))   # text, not markup: a point has [ ]
    Console(width=max(160, Console().width), soft_wrap=True).print(t)
    good = sum(1 for c in checks if c.ok)
    print(f"{good} of {len(checks)} point(s) pass")


def register(app: typer.Typer) -> None:
    """Add ``ems gateway`` to the ``ems`` app."""
    app.add_typer(gateway, name="gateway")
