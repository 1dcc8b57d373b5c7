"""``ems install-service``, ``ems token show/rotate`` (issue 26), ``ems token create/list/revoke``
(named tokens with scopes, issue 28).

Registered on the ``ems`` app by :func:`register` (from ``services.orchestrator.cli.main``).
"""

from __future__ import annotations

import getpass
import os
import sys
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated

import typer

from services.orchestrator.cli.common import EXIT_ERROR, DataDir, _err, _fail, _out, _settings
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import SERVICE_ORDER, load_handles, stack_token_file
from shared.errors import EmsError

token_app = typer.Typer(help="The stack's API token (the token file in the data directory): "
                             "show it, rotate it; named tokens with scopes (the token store): "
                             "create, list, revoke.", no_args_is_help=True)


def _token_path(settings: OrchestratorSettings) -> Path:
    """The token file a stack of the data directory uses (the state names it when one runs)."""
    handles = load_handles(settings.data_dir)
    if handles is not None and handles.token_file is not None:
        return handles.token_file
    return stack_token_file(settings, settings.data_dir.resolve()).path


@token_app.command("show")
def token_show(data_dir: DataDir = None) -> None:
    """Print the current API token (for a client, or the operator's page's login)."""
    from shared.tokens import read_token_file

    settings = _settings(data_dir)
    try:
        body = read_token_file(_token_path(settings))
    except EmsError as exc:
        raise _fail(exc) from None
    typer.echo(body.current)


@token_app.command("rotate")
def token_rotate(
    data_dir: DataDir = None,
    grace_s: Annotated[float | None, typer.Option(
        min=0, max=7 * 86400,
        help="how long the old token stays accepted [s] (default EMS_TOKEN_GRACE_S, 600)")]
        = None,
) -> None:
    """A new API token; the old one stays accepted by every service for the grace period.

    The running services read the token file again at their next request: no restart.
    """
    from shared.tokens import rotate_token_file

    settings = _settings(data_dir)
    grace = settings.token_grace_s if grace_s is None else grace_s
    try:
        path = _token_path(settings)
        given = stack_token_file(settings, settings.data_dir.resolve())
        body = rotate_token_file(path, grace_s=grace)
    except EmsError as exc:
        raise _fail(exc) from None
    until = max((p.valid_until_utc for p in body.previous), default=None)
    old = (f"the old one is accepted until {until.astimezone(UTC):%Y-%m-%d %H:%M:%S} UTC "
           f"({grace:.0f} s)" if until is not None and grace > 0 else
           "the old one is refused from now on")
    _out().print(f"rotated the API token in {path}: {old}; `ems token show` prints the new one",
                 highlight=False)
    if given.explicit is not None:
        _err().print(f"[yellow]note:[/yellow] {given.given_as} gives a token in this shell; "
                     "unset it (a client of the stack reads the token file) — `ems up` "
                     "refuses a retired one", highlight=False)


def _store_path(settings: OrchestratorSettings) -> Path:
    """The token store of the data directory (``EMS_TOKEN_STORE_FILE`` names another)."""
    from shared.auth import TOKEN_STORE_NAME

    return settings.token_store_file or settings.data_dir.resolve() / TOKEN_STORE_NAME


@token_app.command("create")
def token_create(
    name: Annotated[str, typer.Argument(help="the principal's name: a-z, 0-9, _ . - (≤ 63)")],
    scope: Annotated[str, typer.Option(
        help="comma-separated scopes: read, operate, control, train, admin")],
    expires: Annotated[str | None, typer.Option(
        help="lifetime, e.g. 30d, 12h, 90m (default: until revoked)")] = None,
    data_dir: DataDir = None,
) -> None:
    """Create a named token and print it once (only its HMAC is stored)."""
    import re

    from shared.auth import NAME_PATTERN, create_token, parse_duration, parse_scopes
    from shared.errors import InvalidInput

    settings = _settings(data_dir)
    try:
        if not re.fullmatch(NAME_PATTERN, name):
            raise InvalidInput(f"{name!r} is not a token name (a-z, 0-9, _ . -, ≤ 63, "
                               "starting with a letter or digit)")
        scopes = parse_scopes(scope)
        lifetime = parse_duration(expires) if expires is not None else None
        token, entry = create_token(_store_path(settings), name, scopes, expires_in=lifetime)
    except EmsError as exc:
        raise _fail(exc) from None
    until = (f"until {entry.expires_utc:%Y-%m-%d %H:%M} UTC" if entry.expires_utc
             else "until revoked")
    _err().print(f"created {name} ({', '.join(entry.scopes)}), valid {until}; the token is "
                 "printed once, below — it cannot be shown again", highlight=False)
    typer.echo(token)


@token_app.command("list")
def token_list(data_dir: DataDir = None) -> None:
    """The named tokens: name, scopes, created, expiry, state (never the token)."""
    from shared.auth import read_store, token_state

    settings = _settings(data_dir)
    path = _store_path(settings)
    if not path.exists():
        _out().print(f"no named tokens ({path} does not exist)", highlight=False)
        return
    try:
        body = read_store(path)
    except EmsError as exc:
        raise _fail(exc) from None
    now = datetime.now(UTC)
    for t in body.tokens:
        expires = f"{t.expires_utc:%Y-%m-%d %H:%M}" if t.expires_utc else "-"
        typer.echo(f"{t.name}\t{','.join(t.scopes)}\tcreated {t.created_utc:%Y-%m-%d %H:%M}"
                   f"\texpires {expires}\t{token_state(t, now)}")


@token_app.command("revoke")
def token_revoke(
    name: Annotated[str, typer.Argument(help="the token's name")],
    data_dir: DataDir = None,
) -> None:
    """Revoke a named token: every running service refuses it at its next request."""
    from shared.auth import revoke_token

    settings = _settings(data_dir)
    try:
        revoke_token(_store_path(settings), name)
    except EmsError as exc:
        raise _fail(exc) from None
    _out().print(f"revoked {name}", highlight=False)


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, mode 0600 from the start (it holds settings)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def install_service(
    data_dir: DataDir = None,
    user: Annotated[bool, typer.Option(
        "--user/--system", help="a unit of your own systemd manager (systemctl --user), or "
        "of the system's (as root, with User=)")] = True,
    print_only: Annotated[bool, typer.Option(
        "--print", help="print the unit and write nothing")] = False,
    unit_dir: Annotated[Path | None, typer.Option(
        help="where to write the unit (default: ~/.config/systemd/user, or "
             "/etc/systemd/system with --system)")] = None,
    name: Annotated[str | None, typer.Option(
        help="the unit's name (default resems-<hash of the data directory>.service)")] = None,
    run_as: Annotated[str | None, typer.Option(
        help="--system: the user the services run as (default: you)")] = None,
    force: Annotated[bool, typer.Option(help="replace a unit file that exists")] = False,
) -> None:
    """Write a systemd unit that runs `ems up` for the data directory and restarts it always.

    The unit runs `ems up --foreground` (Type=notify, Restart=always, a watchdog); the
    services survive a supervisor restart, which adopts them. The EMS_* settings of this
    shell go into <data dir>/ems-service.env (mode 0600), the API token stays in the token
    file. Prints how to enable it.
    """
    from services.orchestrator.stack.systemd import (
        ENV_FILE_NAME,
        UnitSpec,
        default_unit_name,
        enable_hint,
        environment_file,
        render_unit,
        unit_directory,
    )
    settings = _settings(data_dir)
    data = settings.data_dir.resolve()
    unit = name or default_unit_name(data)
    env_file = data / ENV_FILE_NAME
    try:
        spec = UnitSpec(unit=unit, data_dir=data, python=sys.executable,
                        working_dir=Path.cwd().resolve(), env_file=env_file, user=user,
                        run_as=None if user else (run_as or getpass.getuser()),
                        ready_timeout_s=settings.ready_timeout_s,
                        stop_timeout_s=settings.stop_timeout_s,
                        n_services=len(SERVICE_ORDER) + 1)
        text = render_unit(spec)
        env_text = environment_file(os.environ)
    except EmsError as exc:
        raise _fail(exc) from None
    if print_only:
        typer.echo(text, nl=False)
        names = [ln.split("=", 1)[0] for ln in env_text.splitlines()
                 if ln and not ln.startswith("#")]
        _err().print(f"# {env_file} (mode 0600) would hold: {', '.join(names) or 'nothing'}",
                     highlight=False)
        return
    target = (unit_dir or unit_directory(user)) / unit
    if target.exists() and not force:
        _err().print(f"[red]error:[/red] {target} exists (--force replaces it)", highlight=False)
        raise typer.Exit(EXIT_ERROR)
    try:
        data.mkdir(parents=True, exist_ok=True)
        # the token now (a given EMS_API_TOKEN too), so `ems token show` works before a start
        stack_token_file(settings, data).ensure(settings.token_grace_s)
        _write_private(env_file, env_text)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
    except EmsError as exc:
        raise _fail(exc) from None
    except OSError as exc:
        _err().print(f"[red]error:[/red] cannot write {target}: {exc}", highlight=False)
        raise typer.Exit(EXIT_ERROR) from None
    _out().print(f"wrote {target} and {env_file} ({datetime.now(UTC):%Y-%m-%d %H:%M} UTC); "
                 "enable and start it with:", highlight=False)
    for line in enable_hint(unit, user, target):
        typer.echo(f"  {line}")


def register(app: typer.Typer) -> None:
    app.command("install-service")(install_service)
    app.add_typer(token_app, name="token")
