"""``ems identify`` (issue 17): fit the gray-box parameters from a run or a measurement CSV.

The I/O around :mod:`services.orchestrator.run.identify`: a run's steps come from the datastore's columnar read
(the datastore ``ems up`` runs in the data directory, one started for the read, or
``--datastore-url``), a CSV from a file (``docs/identification.md``). The identified building
description is written as YAML with its provenance under ``<data dir>/buildings/``; a
per-zone validation table is printed (or ``--json``).

``ems identify export-csv RUN`` writes a run's data in the CSV format, so a run and a real
building's measurements take the same path.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from services.orchestrator.run.identified import BUILDINGS_DIR, read_run_frame
from services.orchestrator.settings import OrchestratorSettings
from shared.cli_input import data_dir_of, error_line, run_id_checked, settings_or_usage_error
from shared.errors import EmsError

if TYPE_CHECKING:

    from services.orchestrator.run.identify import Identification
    from shared.clients.datastore import DatastoreClient

EXIT_ERROR = 2
"""Identified descriptions go to ``<data dir>/buildings/``."""
MILLI = 1e3

app = typer.Typer(invoke_without_command=True)

DataDir = Annotated[
    Path | None, typer.Option("--data-dir", help="data directory (default: EMS_DATA_DIR or ./var)")
]
DatastoreUrl = Annotated[str | None, typer.Option(
    help="read runs from this datastore (default: the one `ems up` runs in the data directory, "
         "else one started for the read)")]
BuildingFile = Annotated[Path | None, typer.Option(
    "--building", help="the nominal building description (default: EMS_BUILDING_FILE or the "
                       "shipped one); it gives the zones and the fit's start and bounds")]


def _settings(data_dir: Path | None) -> OrchestratorSettings:
    """The ``EMS_*`` settings and the data directory, checked (one-line usage errors)."""
    s = settings_or_usage_error(OrchestratorSettings)
    checked = data_dir_of(data_dir, s)
    return s.model_copy(update={"data_dir": checked}) if data_dir is not None else s


def _fail(exc: EmsError) -> typer.Exit:
    error_line(exc.detail)
    return typer.Exit(EXIT_ERROR)


@contextlib.contextmanager
def _datastore(settings: OrchestratorSettings, url: str | None) -> Iterator[DatastoreClient]:
    from services.orchestrator.study.compare import datastore_of
    from shared.clients.datastore import DatastoreClient

    if url is None:
        with datastore_of(settings) as client:
            yield client
        return
    client = DatastoreClient(url, token=settings.api_tokens(), timeout_s=settings.http_timeout_s,
                             tls=settings.client_tls())
    try:
        yield client
    finally:
        client.close()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def validation_table(result: Identification) -> Table:
    """Per zone: one-step and H-step validation RMSE, nominal against identified [mK]."""
    val = result.validation
    h = val.horizon
    table = Table(title=escape(f"validation RMSE [mK], {val.period.start_utc:%Y-%m-%d %H:%M} – "
                               f"{val.period.end_utc:%Y-%m-%d %H:%M} UTC ({val.transitions} "
                               f"steps, {val.windows} {h}-step windows)"))
    table.add_column("zone")
    for col in ("1-step nominal", "1-step identified", f"{h}-step nominal",
                f"{h}-step identified"):
        table.add_column(col, justify="right")

    def cells(values: list[float]) -> list[str]:
        return [f"{MILLI * v:.1f}" for v in values]

    for z in val.zones:
        table.add_row(z.zone, *cells([z.one_step_nominal_k, z.one_step_identified_k,
                                      z.horizon_nominal_k, z.horizon_identified_k]))
    w = val.weighted(result.nominal.metric_weights)
    table.add_row("[bold]C-weighted[/bold]", *cells([w["one_step_nominal_k"],
                                                     w["one_step_identified_k"],
                                                     w["horizon_nominal_k"],
                                                     w["horizon_identified_k"]]))
    return table


def parameter_table(result: Identification) -> Table:
    table = Table(title="parameters (bounds: "
                        f"{result.lower[0] / result.params[0].nominal:g}–"
                        f"{result.upper[0] / result.params[0].nominal:g} × nominal)")
    for col, just in (("parameter", "left"), ("nominal", "right"), ("identified", "right"),
                      ("ratio", "right"), ("", "left")):
        table.add_column(col, justify=just)  # type: ignore[arg-type]
    for name, p in result.parameters_json().items():
        table.add_row(escape(name), f"{p['nominal']:g}", f"{p['identified']:g}", f"{p['ratio']:.3f}",
                      "at bound" if p["at_bound"] else "")
    return table


@app.callback()
def identify(
    ctx: typer.Context,
    run: Annotated[str | None, typer.Option(help="identify from this run's data")] = None,
    csv: Annotated[Path | None, typer.Option(
        help="identify from a measurement CSV (docs/identification.md)", exists=True,
        dir_okay=False)] = None,
    train: Annotated[str | None, typer.Option(
        help="training period START..END (ISO dates or times, END exclusive; without an "
             "offset in the building's time zone), e.g. 2023-01-08..2023-02-05")] = None,
    validate: Annotated[str | None, typer.Option(
        help="held-out validation period START..END, not overlapping --train")] = None,
    out: Annotated[Path | None, typer.Option(
        help="the identified description's YAML (default: <data dir>/buildings/"
             "<name>-<version>.yaml)")] = None,
    horizon: Annotated[int | None, typer.Option(
        min=1, max=336, help="steps of the multi-step error (default: the OCP horizon)")] = None,
    stride: Annotated[int, typer.Option(
        min=1, help="a multi-step training window every N steps")] = 8,
    one_step_only: Annotated[bool, typer.Option(
        help="skip the multi-step refinement")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the fit summary as JSON")] = False,
    building_file: BuildingFile = None,
    datastore_url: DatastoreUrl = None,
    data_dir: DataDir = None,
) -> None:
    """Fit the gray-box model's parameters to a run's or a CSV's data.

    Fits C, H_air, H_ground, β and the server heat (DESIGN §2.2) on training weeks, validates
    one-step and 48-step errors per zone on held-out weeks, and writes a new building
    description with its provenance. `ems identify export-csv RUN` exports a run in the CSV
    format (docs/identification.md)."""
    if ctx.invoked_subcommand is not None:
        return
    from services.orchestrator.run import identify as ident
    from shared.building import load_building
    from shared.version import code_version

    if (run is None) == (csv is None):
        raise typer.BadParameter("give one of --run RUN or --csv FILE")
    if train is None or validate is None:
        raise typer.BadParameter("give --train START..END and --validate START..END")
    if run is not None:
        run_id_checked(run, "--run")
    settings = _settings(data_dir)
    try:
        building = load_building(building_file or settings.building_file)
        tz = building.site.timezone
        train_p, val_p = ident.parse_period(train, tz), ident.parse_period(validate, tz)
        if csv is not None:
            series = ident.read_csv(csv, building)
            source: dict[str, Any] = {"kind": "csv", "file": str(csv.resolve()),
                                      "sha256": _file_sha256(csv)}
        else:
            assert run is not None
            with _datastore(settings, datastore_url) as client:
                frame, source = read_run_frame(client, run, building)
            series = ident.series_from_frame(frame, building)
        status = Console(stderr=True).status("fitting …")
        with status if not as_json else contextlib.nullcontext():
            result = ident.identify(series, building, train_p, val_p, horizon=horizon,
                                    stride=stride, multi_step=not one_step_only)
        identified = ident.with_provenance(result, source, code_version())
        path = out or (settings.data_dir / BUILDINGS_DIR
                       / f"{identified.name}-{identified.version}.yaml")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(ident.building_yaml(identified))
    except EmsError as exc:
        raise _fail(exc) from None
    if as_json:
        typer.echo(json.dumps({"building_file": str(path), **(identified.provenance or {})},
                              indent=2))
        return
    console = Console()
    console.print(parameter_table(result))
    console.print(validation_table(result))
    for st in result.stages:
        console.print(f"{st.name}: {st.nfev} evaluations, training RMSE {MILLI * st.rmse_k:.1f} "
                      f"mK, {st.message}", highlight=False)
    at_bound = [n for n, p in result.parameters_json().items() if p["at_bound"]]
    if at_bound:
        console.print(f"[yellow]{len(at_bound)} of {len(result.params)} parameters at a bound[/]"
                      ": the data do not pin them within the bounds, or they absorb what the "
                      "model lacks (closed-loop data, unmodelled gains: docs/identification.md)",
                      highlight=False)
    console.print(f"building description: {path}  (version {identified.version}; "
                  f"EMS_BUILDING_FILE={path} loads it)", highlight=False)


@app.command("export-csv")
def export_csv(
    run: Annotated[str, typer.Argument(help="run id")],
    out: Annotated[Path | None, typer.Option(
        help="CSV file (default: <data dir>/identification/<run>.csv)")] = None,
    building_file: BuildingFile = None,
    datastore_url: DatastoreUrl = None,
    data_dir: DataDir = None,
) -> None:
    """Write a run's data as an identification CSV (docs/identification.md): what
    `ems identify --csv` reads, and what a real building's export should look like."""
    from services.orchestrator.run.identify import write_csv
    from shared.building import load_building

    run_id_checked(run, "RUN")
    settings = _settings(data_dir)
    try:
        building = load_building(building_file or settings.building_file)
        with _datastore(settings, datastore_url) as client:
            frame, _ = read_run_frame(client, run, building)
    except EmsError as exc:
        raise _fail(exc) from None
    path = out or settings.data_dir / "identification" / f"{run}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_csv(frame, path)
    Console().print(f"{len(frame)} rows of run {run}: {path}", highlight=False)


def register(parent: typer.Typer) -> None:
    parent.add_typer(app, name="identify")
