"""``ems serve``, ``up``, ``status``, ``restart``, ``down``, ``env``, ``report``, ``backup``,
``restore`` (DESIGN §8).

Registered on the top-level ``ems`` app by :func:`register`. Heavy imports (uvicorn,
pandas, matplotlib) happen inside the commands so ``ems --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from services.orchestrator.cli.common import (
    EXIT_ERROR,
    EXIT_NOT_READY,
    EXIT_NOT_RUNNING,
    DataDir,
    _err,
    _fail,
    _out,
    _settings,
)
from services.orchestrator.stack.processes import (
    GATEWAY_SERVE,
    SERVICE_ORDER,
    SERVICE_SETTINGS,
    UI_SERVICE,
    by_path,
)
from shared.auth import check_anonymous_reads
from shared.cli_input import (
    building_checked,
    data_dir_checked,
    error_line,
    one_line,
    run_id_checked,
    settings_or_usage_error,
    usage_error,
)
from shared.errors import EmsError
from shared.settings import DEFAULT_PORTS


def _database_url_checked(url: str | None) -> None:
    """A URL SQLAlchemy can open (a known dialect and driver), or a usage error; the URL is
    not repeated in the message (it may hold a password)."""
    if url is None:
        return
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError, NoSuchModuleError

    try:
        parsed = make_url(url)
    except ArgumentError:
        raise usage_error("not an SQLAlchemy URL (e.g. postgresql+psycopg://user@host/db, "
                          "sqlite:///path)", "--database-url / EMS_DATABASE_URL") from None
    try:
        parsed.get_dialect()
    except NoSuchModuleError:
        raise usage_error(f"no SQLAlchemy dialect {parsed.drivername!r}",
                          "--database-url / EMS_DATABASE_URL") from None


def serve(
    service: Annotated[str, typer.Argument(help=f"one of: {', '.join(SERVICE_ORDER)}, {UI_SERVICE}, gateway")],
    host: Annotated[str | None, typer.Option(
        help="interface to bind (default: EMS_<SERVICE>_HOST, else 127.0.0.1); beyond "
             "loopback only with TLS (EMS_TLS_CERT_FILE, EMS_TLS_KEY_FILE)")] = None,
    port: Annotated[int | None, typer.Option(min=1, max=65_535,
                                             help="port (default: the service's)")] = None,
    log_level: Annotated[str, typer.Option(help="uvicorn log level")] = "info",
    access_log: Annotated[bool, typer.Option(help="log every request")] = False,
) -> None:
    """Run one service in the foreground (uvicorn, ``services.<name>.app:create_app``),
    over HTTPS when ``EMS_TLS_CERT_FILE`` and ``EMS_TLS_KEY_FILE`` are set."""
    import sys

    import uvicorn
    from uvicorn.config import LOG_LEVELS

    from services.orchestrator.stack.processes import ServiceSpec
    from shared.settings import ServiceHosts
    from shared.tls import TlsConfigError, check_bind

    if log_level not in LOG_LEVELS:
        raise usage_error(f"{log_level!r} is not one of {', '.join(LOG_LEVELS)}", "--log-level")
    if service not in SERVICE_SETTINGS:
        raise usage_error(f"unknown service {service!r}; known: {', '.join(SERVICE_SETTINGS)}",
                          "SERVICE")
    # the service's settings, data directory and building description are checked here: a
    # bad one is one line now, not a traceback from the app factory inside uvicorn
    settings = settings_or_usage_error(by_path(SERVICE_SETTINGS[service]))
    data_dir_checked(settings.data_dir, "EMS_DATA_DIR")
    building_checked(settings.building_file)
    if service == "gateway":    # not part of `ems up`: it runs at a site, beside a building
        serve_gateway = by_path(GATEWAY_SERVE)
        raise typer.Exit(serve_gateway(host, port, log_level, access_log, settings=settings))
    spec = ServiceSpec.default(service, port)
    host = host or ServiceHosts().host_of(service) or "127.0.0.1"
    try:
        # the TLS files and the token file are checked to load here: a missing one is one
        # line and exit 2, not a traceback from uvicorn
        tls = settings.server_tls()
        warning = check_bind(service, host, tls, allow_plaintext=settings.allow_plaintext)
        settings.api_tokens()
    except (TlsConfigError, EmsError) as exc:
        why = exc.detail if isinstance(exc, EmsError) else str(exc)
        print(f"error: {service} does not start: {one_line(why)}", file=sys.stderr)
        raise typer.Exit(EXIT_ERROR) from None
    try:    # after the TLS check: a plaintext bind beyond loopback is named first
        check_anonymous_reads(settings.allow_anonymous_reads, host)
    except EmsError as exc:
        raise usage_error(exc.detail, "EMS_ALLOW_ANONYMOUS_READS") from None
    if warning:
        print(warning, file=sys.stderr)
    uvicorn.run(spec.app, factory=True, host=host, port=spec.port, log_level=log_level,
                access_log=access_log, **({} if tls is None else tls.uvicorn_kwargs()))


def up(
    data_dir: DataDir = None,
    database_url: Annotated[
        str | None, typer.Option(help="datastore SQLAlchemy URL (default: SQLite in data dir)")
    ] = None,
    host: Annotated[str | None, typer.Option(help="interface to bind (default 127.0.0.1)")] = None,
    timeout: Annotated[float | None, typer.Option(help="seconds to wait for /ready")] = None,
    foreground: Annotated[bool, typer.Option(
        help="be the supervisor, in this process, for an init system that restarts it (no "
             "keeper); what still runs is adopted")] = False,
    systemd_unit: Annotated[str | None, typer.Option(
        help="with --foreground: the systemd unit this runs as (`ems down` stops it there)")]
        = None,
    systemd_user: Annotated[bool, typer.Option(
        help="with --systemd-unit: a unit of the user's manager (systemctl --user)")] = False,
) -> None:
    """Start every service on loopback under a supervisor that keeps them running.

    A keeper process restarts the supervisor if it dies; a stack whose supervisor and keeper
    both died is taken over (its running services adopted). `ems install-service` writes a
    systemd unit that runs `ems up --foreground` instead.
    """
    from services.orchestrator.stack.processes import start_services

    settings = _settings(data_dir, write=True, database_url=database_url, host=host,
                         ready_timeout_s=timeout)
    _database_url_checked(settings.database_url)
    building_checked(settings.building_file)   # every service loads it: refused here, once
    if (systemd_unit or systemd_user) and not foreground:
        _err().print("[red]error:[/red] --systemd-unit and --systemd-user go with --foreground "
                     "(what the unit of `ems install-service` runs)", highlight=False)
        raise typer.Exit(EXIT_ERROR)
    if foreground:
        init = ({"kind": "systemd", "unit": systemd_unit, "user": systemd_user}
                if systemd_unit else {"kind": "foreground"})
        try:
            start_services(settings, foreground=init)   # exec: returns only by an error
        except EmsError as exc:
            raise _fail(exc) from None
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
    if handles.adopted:
        _out().print(f"took the stack over: {', '.join(handles.adopted)} kept running")
    _out().print(f"state: {handles.state_file}; API token: {handles.token_file} "
                 "(`ems token show` prints it)")
    if UI_SERVICE in handles.services:
        _out().print(f"operator's page: {handles.services[UI_SERVICE].url}/ (log in with the "
                     "API token)")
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

    Asks with `EMS_API_TOKEN` / `EMS_API_TOKEN_FILE` when one is set (a `read` token is
    enough), else with the stack's own. Exit 1 if a service is not ready or the supervisor is
    not running.
    """
    from services.orchestrator.stack.processes import describe_exit, load_handles, service_status

    settings = _settings(data_dir)
    try:
        handles = load_handles(settings.data_dir)
    except EmsError as exc:
        raise _fail(exc) from None
    if handles is None:
        _err().print(f"no services started from {settings.data_dir.resolve()} "
                          "(`ems up` starts them)")
        raise typer.Exit(EXIT_NOT_RUNNING)
    given = settings.api_tokens() if settings.api_token or settings.api_token_file else None
    rows = service_status(handles, token=given)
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
    sup_alive = handles.supervisor_running()
    if sup is not None and sup_alive:
        _out().print(f"supervisor: pid {sup.pid} [green]running[/green] (log {sup.log_file})",
                     highlight=False)
    else:
        _out().print("supervisor: [red]not running[/red] — nothing restarts a service that "
                     "dies; `ems up` takes the stack over", highlight=False)
    init = handles.init or {}
    if init.get("kind") == "systemd":
        _out().print(f"init: systemd unit {init.get('unit')}"
                     f"{' (user)' if init.get('user') else ''} restarts the supervisor")
    elif handles.keeper is not None:
        k = handles.keeper
        _out().print(f"keeper: pid {k.pid} "
                     + ("[green]running[/green]" if k.alive() else "[red]not running[/red]")
                     + f" (restarts a dead supervisor; log {k.log_file})", highlight=False)

    if not all(s.ready for s in rows) or not sup_alive:
        raise typer.Exit(EXIT_NOT_READY)


def restart(
    service: Annotated[str, typer.Argument(help=f"one of: {', '.join(SERVICE_ORDER)}")],
    data_dir: DataDir = None,
) -> None:
    """Restart one service of the stack `ems up` started and wait until it is ready."""
    from services.orchestrator.stack.processes import load_handles, restart_service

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
    from services.orchestrator.stack.processes import (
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

    from services.orchestrator.stack.processes import load_handles

    settings = _settings(data_dir)
    try:
        handles = load_handles(settings.data_dir)
    except EmsError as exc:
        raise _fail(exc) from None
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
    from services.orchestrator.stack.processes import load_handles
    from services.orchestrator.study.datastore_io import read_study_inputs
    from services.orchestrator.study.report import write_study_report
    from shared.clients.datastore import DatastoreClient
    from shared.tokens import TokenFile, TokenSource

    if source not in ("prediction", "residual"):
        raise usage_error(f"{source!r} is not prediction or residual", "--source")
    for run_id in runs:
        run_id_checked(run_id, "RUNS")
    settings = _settings(data_dir, write=out is None)
    if out is not None:
        data_dir_checked(out, "--out")
    building = building_checked(settings.building_file)
    try:
        # EMS_API_TOKEN(_FILE) when given, else the token file of the stack that runs here
        given = settings.api_tokens()
        token: TokenSource = given
        url = datastore_url
        if url is None:
            handles = load_handles(settings.data_dir)
            if handles is not None and "datastore" in handles.services:
                url = handles.url("datastore")
                if not given.enabled and handles.token_file is not None:
                    token = TokenFile(handles.token_file)
            else:
                url = settings.datastore_url
    except EmsError as exc:
        raise _fail(exc) from None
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
    from services.orchestrator.stack.backup import StoreLocations
    from services.orchestrator.stack.backup import backup as do_backup
    from services.orchestrator.stack.processes import load_handles

    settings = _settings(data_dir)
    data_dir_checked(dest, "DEST")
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
    from services.orchestrator.stack.backup import StoreLocations
    from services.orchestrator.stack.backup import restore as do_restore
    from services.orchestrator.stack.processes import load_handles

    if not src.is_dir():
        raise usage_error(f"{src} is not a directory `ems backup` wrote", "SRC")
    settings = _settings(data_dir, write=True)
    try:
        handles = load_handles(settings.data_dir)
        if handles is not None and any(p.alive() for p in handles.services.values()):
            error_line(f"services are running on {settings.data_dir.resolve()}: "
                       "`ems down` first")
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
    from services.orchestrator.stack.certs import init_certs, next_steps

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
    from services.orchestrator.cli.stack_cli import register as register_stack

    register_stack(app)
    from services.orchestrator.cli.run_cli import register as register_runs

    register_runs(app)
    from services.orchestrator.cli.identify_cli import register as register_identify

    register_identify(app)
    from services.orchestrator.cli.building_cli import register as register_building

    register_building(app)
