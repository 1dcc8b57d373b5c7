"""``ems serve``, ``up``, ``status``, ``restart``, ``down``, ``env``, ``report``, ``backup``,
``restore`` (DESIGN §8).

Registered on the top-level ``ems`` app by :func:`register`. Heavy imports (uvicorn,
pandas, matplotlib) happen inside the commands so ``ems --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from services.orchestrator.processes import SERVICE_ORDER, UI_SERVICE
from services.orchestrator.settings import OrchestratorSettings
from shared.errors import EmsError
from shared.settings import DEFAULT_PORTS, ServiceSettings


def _out() -> Console:
    # Built per command, so the terminal's width (COLUMNS) at call time counts.
    return Console()


def _err() -> Console:
    return Console(stderr=True)


EXIT_NOT_READY = 1
EXIT_ERROR = 2
EXIT_NOT_RUNNING = 3

DataDir = Annotated[
    Path | None,
    typer.Option("--data-dir", help="data directory (default: EMS_DATA_DIR or ./var)"),
]


def _settings(data_dir: Path | None = None, **overrides: object) -> OrchestratorSettings:
    base = OrchestratorSettings()
    changes = {k: v for k, v in overrides.items() if v is not None}
    if data_dir is not None:
        changes["data_dir"] = data_dir
    return base.model_copy(update=changes) if changes else base


def _fail(exc: EmsError, code: int = EXIT_ERROR) -> typer.Exit:
    # soft_wrap: a one-line message stays one line whatever the terminal's width
    _err().print(f"[red]error:[/red] {exc.detail}", highlight=False, soft_wrap=True)
    return typer.Exit(code)


def serve(
    service: Annotated[str, typer.Argument(help=f"one of: {', '.join(SERVICE_ORDER)}, {UI_SERVICE}, gateway")],
    host: Annotated[str | None, typer.Option(
        help="interface to bind (default: EMS_<SERVICE>_HOST, else 127.0.0.1); beyond "
             "loopback only with TLS (EMS_TLS_CERT_FILE, EMS_TLS_KEY_FILE)")] = None,
    port: Annotated[int | None, typer.Option(help="port (default: the service's)")] = None,
    log_level: Annotated[str, typer.Option(help="uvicorn log level")] = "info",
    access_log: Annotated[bool, typer.Option(help="log every request")] = False,
) -> None:
    """Run one service in the foreground (uvicorn, ``services.<name>.app:create_app``),
    over HTTPS when ``EMS_TLS_CERT_FILE`` and ``EMS_TLS_KEY_FILE`` are set."""
    import sys

    import uvicorn

    from services.orchestrator.processes import ServiceSpec
    from shared.settings import ServiceHosts
    from shared.tls import check_bind

    if service == "gateway":    # not part of `ems up`: it runs at a site, beside a building
        from services.gateway.serve import serve_gateway

        raise typer.Exit(serve_gateway(host, port, log_level, access_log))
    if service not in (*SERVICE_ORDER, UI_SERVICE):
        _err().print(f"[red]error:[/red] unknown service {service!r}; "
                          f"known: {', '.join((*SERVICE_ORDER, UI_SERVICE))}")
        raise typer.Exit(EXIT_ERROR)
    spec = ServiceSpec.default(service, port)
    try:
        # The service's own settings, read here once so that a bad setting (a secret given
        # twice, a TLS file missing) is one line and exit 2, not a traceback from uvicorn.
        settings = service_settings_class(service)()
        host = host or ServiceHosts().host_of(service) or "127.0.0.1"
        tls = settings.server_tls()
        warning = check_bind(service, host, tls, allow_plaintext=settings.allow_plaintext)
    except ValueError as exc:   # SecretFileError, TlsConfigError, pydantic's ValidationError
        print(f"error: {service} does not start: {one_line(exc)}", file=sys.stderr)
        raise typer.Exit(EXIT_ERROR) from None
    if warning:
        print(warning, file=sys.stderr)
    uvicorn.run(spec.app, factory=True, host=host, port=spec.port, log_level=log_level,
                access_log=access_log, **({} if tls is None else tls.uvicorn_kwargs()))


def service_settings_class(service: str) -> type[ServiceSettings]:
    """The settings class of a service of ``ems serve`` (``services.<name>.settings``)."""
    import importlib

    classes = {"datastore": "DatastoreSettings", "estimator": "EstimatorSettings",
               "twin": "TwinSettings", "controller": "ControllerSettings", "ui": "UiSettings"}
    module = importlib.import_module(f"services.{service}.settings")
    return getattr(module, classes[service])


def one_line(exc: ValueError) -> str:
    """A settings error as one line: pydantic's errors as ``EMS_NAME: why; …``."""
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        return "; ".join((f"EMS_{'.'.join(map(str, e['loc'])).upper()}: " if e["loc"] else "")
                         + e["msg"] for e in exc.errors())
    return " ".join(str(exc).split())


def up(
    data_dir: DataDir = None,
    database_url: Annotated[
        str | None, typer.Option(help="datastore SQLAlchemy URL (default: SQLite in data dir)")
    ] = None,
    host: Annotated[str | None, typer.Option(help="interface to bind (default 127.0.0.1)")] = None,
    timeout: Annotated[float | None, typer.Option(help="seconds to wait for /ready")] = None,
) -> None:
    """Start every service on loopback under a supervisor that keeps them running."""
    from services.orchestrator.processes import start_services

    settings = _settings(data_dir, database_url=database_url, host=host,
                         ready_timeout_s=timeout)
    with _out().status("starting " + ", ".join(SERVICE_ORDER) + " …"):
        try:
            handles = start_services(settings)
        except EmsError as exc:
            raise _fail(exc) from None
    table = Table(title="resEMS services")
    for col in ("service", "url", "pid", "log"):
        table.add_column(col)
    for name, proc in handles.services.items():
        table.add_row(name, proc.url, str(proc.pid), str(proc.log_file))
    _out().print(table)
    _out().print(f"store: {_without_password(handles.database_url)}")
    if handles.supervisor is not None:
        _out().print(f"supervisor: pid {handles.supervisor.pid}, log "
                     f"{handles.supervisor.log_file} (restarts a service that dies)")
    _out().print(f"state (with the API token): {handles.state_file}")
    if UI_SERVICE in handles.services:
        _out().print(f"operator's page: {handles.services[UI_SERVICE].url}/ (log in with the "
                     "API token: `api_token` in the state file)")
    _out().print("`ems status` checks them, `ems restart SERVICE` restarts one, "
                 "`ems down` stops them.")


def _without_password(url: str) -> str:
    """A database URL fit for a terminal or a log: its password masked."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "(not an SQLAlchemy URL)"


def status(data_dir: DataDir = None) -> None:
    """Health, readiness, restarts and last exit of each service `ems up` started.

    Exit 1 if a service is not ready or the supervisor is not running.
    """
    from services.orchestrator.processes import describe_exit, load_handles, service_status

    settings = _settings(data_dir)
    try:
        handles = load_handles(settings.data_dir)
    except EmsError as exc:
        raise _fail(exc) from None
    if handles is None:
        _err().print(f"no services started from {settings.data_dir.resolve()} "
                          "(`ems up` starts them)")
        raise typer.Exit(EXIT_NOT_RUNNING)
    rows = service_status(handles)
    table = Table(title=f"resEMS services (started {handles.started_utc})")
    for col in ("service", "url", "pid", "process", "health", "ready", "restarts",
                "last exit", "detail"):
        table.add_column(col)

    def mark(ok: bool) -> str:
        return "[green]ok[/green]" if ok else "[red]no[/red]"

    for s in rows:
        detail = s.detail if s.ready else f"{s.detail} (log: {s.log_file})"
        table.add_row(s.name, s.url, str(s.pid), mark(s.alive),
                      f"{mark(s.healthy)} {s.version or ''}", mark(s.ready), str(s.restarts),
                      describe_exit(s.last_exit), "" if s.ready else detail)
    _out().print(table)
    sup = handles.supervisor
    sup_alive = sup is not None and sup.alive()
    if sup is not None and sup_alive:
        _out().print(f"supervisor: pid {sup.pid} [green]running[/green] (log {sup.log_file})",
                     highlight=False)
    else:
        _out().print("supervisor: [red]not running[/red] — nothing restarts a service that "
                     "dies; `ems down` then `ems up` starts a supervised stack", highlight=False)
    if not all(s.ready for s in rows) or not sup_alive:
        raise typer.Exit(EXIT_NOT_READY)


def restart(
    service: Annotated[str, typer.Argument(help=f"one of: {', '.join(SERVICE_ORDER)}")],
    data_dir: DataDir = None,
) -> None:
    """Restart one service of the stack `ems up` started and wait until it is ready."""
    from services.orchestrator.processes import load_handles, restart_service

    settings = _settings(data_dir)
    try:
        handles = load_handles(settings.data_dir)
        if handles is None:
            _err().print(f"no services started from {settings.data_dir.resolve()} "
                         "(`ems up` starts them)")
            raise typer.Exit(EXIT_NOT_RUNNING)
        with _out().status(f"restarting {service} …"):
            proc = restart_service(handles, service, settings)
    except EmsError as exc:
        raise _fail(exc) from None
    _out().print(f"{service}: restarted, pid {proc.pid}, ready at {proc.url} "
                 f"({proc.restarts} restart(s) since `ems up`)")


def down(
    data_dir: DataDir = None,
    timeout: Annotated[float | None, typer.Option(help="seconds before SIGKILL")] = None,
) -> None:
    """Stop the stack `ems up` started, orphans included: SIGTERM, SIGKILL after the timeout."""
    from services.orchestrator.processes import (
        ServiceHandles,
        load_handles,
        stack_orphans,
        stop_services,
    )

    settings = _settings(data_dir, stop_timeout_s=timeout)
    try:
        handles = load_handles(settings.data_dir)
    except EmsError as exc:
        raise _fail(exc) from None
    if handles is None:
        left = stack_orphans(settings.data_dir)
        if not left:
            _out().print(f"nothing to stop in {settings.data_dir.resolve()}")
            return
        # No state file, yet processes of this data directory run: stop them all the same.
        handles = ServiceHandles(services={}, api_token="", data_dir=settings.data_dir.resolve(),
                                 database_url="", host="", state_file=None, started_utc="")
    outcome = stop_services(handles, timeout_s=settings.stop_timeout_s)
    for name, what in outcome.items():
        _out().print(f"{name}: {what}" if name != "orphans"
                     else f"stopped leftover processes: {what}")


def env(data_dir: DataDir = None) -> None:
    """Print `export EMS_...` lines for the stack `ems up` started: eval "$(ems env)"."""
    import shlex

    from services.orchestrator.processes import load_handles

    settings = _settings(data_dir)
    handles = load_handles(settings.data_dir)
    if handles is None:
        _err().print(f"no services started from {settings.data_dir.resolve()}")
        raise typer.Exit(EXIT_NOT_RUNNING)
    for key, value in handles.environment().items():
        typer.echo(f"export {key}={shlex.quote(value)}")


def report(
    runs: Annotated[list[str], typer.Argument(help="run ids, e.g. S0-2023 S1-2023")],
    out: Annotated[Path | None, typer.Option(help="output directory")] = None,
    data_dir: DataDir = None,
    datastore_url: Annotated[
        str | None, typer.Option(help="datastore URL (default: `ems up`'s, else EMS_DATASTORE_URL)")
    ] = None,
    delivered: Annotated[
        bool, typer.Option(help="energy KPIs from the power the plant delivered, as `ems study` "
                                "reports them (--no-delivered: from the controller's plan)")
    ] = True,
    source: Annotated[str, typer.Option(help="r(k): prediction | residual")] = "prediction",
    title: Annotated[str, typer.Option(help="report title")] = "resEMS study report",
    note: Annotated[list[str] | None, typer.Option(
        help="a line for the report's head, e.g. how long the runs took (repeatable)")] = None,
) -> None:
    """Recompute metrics, figures and KPIs of the given runs from the datastore alone."""
    from services.orchestrator.datastore_io import read_study_inputs
    from services.orchestrator.processes import load_handles
    from services.orchestrator.report import write_study_report
    from shared.building import load_building
    from shared.clients.datastore import DatastoreClient

    if source not in ("prediction", "residual"):
        _err().print("[red]error:[/red] --source is prediction or residual")
        raise typer.Exit(EXIT_ERROR)
    settings = _settings(data_dir)
    token = settings.api_token
    url = datastore_url
    if url is None:
        handles = load_handles(settings.data_dir)
        if handles is not None and "datastore" in handles.services:
            url, token = handles.url("datastore"), token or handles.api_token
        else:
            url = settings.datastore_url
    building = load_building(settings.building_file)
    out_dir = out or settings.data_dir / "reports" / "-".join(runs)[:120]
    client = DatastoreClient(url, token=token, timeout_s=settings.http_timeout_s,
                             tls=settings.client_tls())
    try:
        with _out().status("reading runs …") as st:
            table, frames = read_study_inputs(
                client, runs, building, delivered=delivered,
                progress=lambda run_id: st.update(f"reading {run_id} …"),
            )
        result = write_study_report(table, frames, out_dir, building, title=title,
                                    source=source, notes=note or ())  # type: ignore[arg-type]
    except EmsError as exc:
        raise _fail(exc) from None
    finally:
        client.close()
    _out().print(f"report: {result.report_md}")


def _print_manifest(manifest: dict, verb: str, where: Path) -> None:
    table = Table(title=f"{verb} {where}")
    for col in ("part", "backend", "file", "size", "revision", "rows"):
        table.add_column(col)
    for name, part in manifest["parts"].items():
        rows = ", ".join(f"{k} {v}" for k, v in part["rows"].items())
        table.add_row(name, part["backend"], part["file"], f"{part['size_bytes']:,} B",
                      str(part["revision"]), rows)
    n_art = len(manifest["artifacts"])
    size = sum(a["size_bytes"] for a in manifest["artifacts"].values())
    table.add_row("artifacts", "files", "artifacts/", f"{size:,} B", "", f"{n_art} files")
    _out().print(table)


def backup(
    dest: Annotated[Path, typer.Argument(help="a new (or empty) directory for the backup")],
    data_dir: DataDir = None,
) -> None:
    """Back up the store and the model registry (online: the services may keep running)."""
    from services.orchestrator.backup import StoreLocations
    from services.orchestrator.backup import backup as do_backup
    from services.orchestrator.processes import load_handles

    settings = _settings(data_dir)
    try:
        handles = load_handles(settings.data_dir)
        locs = StoreLocations.of(settings.data_dir, datastore_url=(
            handles.database_url if handles is not None else settings.database_url))
        with _out().status(f"backing up into {dest} …"):
            manifest = do_backup(locs, dest)
    except EmsError as exc:
        raise _fail(exc) from None
    _print_manifest(manifest, "backed up into", dest.resolve())


def restore(
    src: Annotated[Path, typer.Argument(help="a directory `ems backup` wrote")],
    data_dir: DataDir = None,
    force: Annotated[bool, typer.Option(help="replace a store that already holds data")] = False,
) -> None:
    """Restore the store and the model registry from a backup (services stopped)."""
    from services.orchestrator.backup import StoreLocations
    from services.orchestrator.backup import restore as do_restore
    from services.orchestrator.processes import load_handles

    settings = _settings(data_dir)
    try:
        handles = load_handles(settings.data_dir)
        if handles is not None and any(p.alive() for p in handles.services.values()):
            _err().print(f"[red]error:[/red] services are running on {settings.data_dir.resolve()}"
                         ": `ems down` first", highlight=False)
            raise typer.Exit(EXIT_ERROR)
        locs = StoreLocations.of(settings.data_dir, datastore_url=settings.database_url)
        with _out().status(f"restoring from {src} …"):
            manifest = do_restore(src, locs, force=force)
    except EmsError as exc:
        raise _fail(exc) from None
    _print_manifest(manifest, "restored from", src.resolve())
    _out().print(f"into {settings.data_dir.resolve()}; `ems up` serves it")


def certs_init(
    directory: Annotated[Path, typer.Option("--dir", help="where the files go")] = Path("certs"),
    hosts: Annotated[list[str] | None, typer.Option(
        "--hosts", help="more names or addresses for every server certificate (repeatable, "
                        "or comma-separated), e.g. the site's host name")] = None,
    force: Annotated[bool, typer.Option(help="replace an existing CA in --dir")] = False,
) -> None:
    """Make a local CA, one server certificate per service and a client certificate."""
    from services.orchestrator.certs import init_certs, next_steps

    names = [h for arg in hosts or [] for h in arg.split(",") if h.strip()]
    try:
        files = init_certs(directory, hosts=names, force=force)
    except EmsError as exc:
        raise _fail(exc) from None
    typer.echo(next_steps(files))


def register(app: typer.Typer) -> None:
    """Add the orchestrator's commands to the ``ems`` app."""
    app.command(help="Run one service in the foreground: "
                     + ", ".join(f"{n} (:{DEFAULT_PORTS[n]})" for n in SERVICE_ORDER)
                     + f", gateway (:{DEFAULT_PORTS['gateway']})"
                     + f", ui (:{DEFAULT_PORTS[UI_SERVICE]})")(serve)
    app.command()(up)
    app.command()(status)
    app.command()(restart)
    app.command()(down)
    app.command()(env)
    app.command()(report)
    app.command()(backup)
    app.command()(restore)
    certs = typer.Typer(help="TLS certificates for the services (a local CA).",
                        no_args_is_help=True)
    certs.command("init")(certs_init)
    app.add_typer(certs, name="certs")
    from services.orchestrator.run_cli import register as register_runs

    register_runs(app)
    from services.orchestrator.identify_cli import register as register_identify

    register_identify(app)
    from services.orchestrator.building_cli import register as register_building

    register_building(app)
