"""What the ``ems`` commands refuse, and how: one line on stderr, exit code 2 (issue 26).

Every command checks its arguments, its ``EMS_*`` settings, its data directory and its
building description with these helpers *before* it starts or calls a service, and raises a
usage error (:func:`usage_error`, a ``typer.BadParameter``). The top-level ``ems`` app is a
:class:`OneLineErrors` group, which prints every usage error click or a command raises as a
single line (``ems run: error: Invalid value for --year: …``) instead of a usage box or a
traceback. An error found later (a service answering 4xx) goes through :func:`error_line`,
the same single line.
"""

from __future__ import annotations

import functools
import os
import re
import sys
from collections.abc import Mapping, Sequence
from datetime import date
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import typer
from pydantic import ValidationError
from pydantic_settings import BaseSettings
from rich.console import Console
from rich.markup import escape
from typer.core import TyperGroup

from shared.errors import InvalidInput, validation_summary
from shared.settings import SecretFileError

if TYPE_CHECKING:
    from shared.building import Building

EXIT_USAGE = 2   # click's code for a usage error; every refused input exits with it
SEED_MAX = 2**32 - 1   # the largest seed a command takes (`--seed`, `--seeds`)
_DAY_RE = re.compile(r"^\d{4}-\d{2}-\d{2}$")
MAX_RUN_ID = 64
RUN_ID_RE = re.compile(rf"^[A-Za-z0-9_.-]{{1,{MAX_RUN_ID}}}$")
"""A run id as the datastore and the controller take it (``RunCreate.run_id``)."""

S = TypeVar("S", bound=BaseSettings)

# click's error base class, as typer raises it: recent typer vendors click (typer._click), older
# typer uses click itself; typer's public BadParameter derives from it either way.
ClickException: Any = next(
    c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def one_line(text: str) -> str:
    """``text`` with every run of whitespace (newlines included) as one space."""
    return " ".join(text.split())


def error_line(message: str, *, prefix: str = "error") -> None:
    """Print ``error: message`` as one line on stderr (red on a terminal), never wrapped:
    rich would wrap a long message at the terminal's width, and markup in a message (a
    ``[kW]``) is printed as it is."""
    Console(stderr=True, soft_wrap=True, highlight=False).print(
        f"[red]{escape(prefix)}:[/red] {escape(one_line(message))}")


def usage_error(message: str, hint: str | None = None) -> typer.BadParameter:
    """A usage error naming ``hint`` (an option, ``EMS_…`` variable or argument)."""
    return typer.BadParameter(one_line(message), param_hint=hint)


class OneLineErrors(TyperGroup):
    """The ``ems`` group: a usage error (a bad option, argument, setting or file) is one
    line on stderr with exit code 2, not click's usage text and typer's boxed panel.

    click's standalone mode prints the error itself; this runs the command with
    ``standalone_mode=False`` and prints it here. Help (``--help``, no arguments) and exit
    codes are click's.
    """

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None,
             complete_var: str | None = None, standalone_mode: bool = True,
             windows_expand_args: bool = True, **extra: Any) -> Any:
        run = functools.partial(super().main, args, prog_name, complete_var,
                                standalone_mode=False,
                                windows_expand_args=windows_expand_args, **extra)
        if not standalone_mode:
            return run()
        try:
            rv = run()
        except ClickException as exc:
            message, code = str(exc.format_message()), int(getattr(exc, "exit_code", 1))
            if type(exc).__name__ == "NoArgsIsHelpError":
                # `ems` alone: typer's rich help is printed as this error is made (plain
                # click's is the message); the exit code stays click's
                if message.strip():
                    typer.echo(message, err=True)
                sys.exit(code)
            ctx = getattr(exc, "ctx", None)
            where = ctx.command_path if ctx is not None else (prog_name or "ems")
            error_line(message, prefix=f"{where}: error")
            sys.exit(code)
        except typer.Abort:
            error_line("aborted")
            sys.exit(1)
        # with standalone_mode=False click returns an Exit's code, or the command's None
        sys.exit(rv if isinstance(rv, int) else 0)


def settings_or_usage_error(cls: type[S], options: Mapping[str, str] | None = None,
                            **values: Any) -> S:
    """``cls(**values)`` (its ``EMS_*`` environment read, ``values`` from the command's
    options winning), or a usage error naming the first bad field's option (``options``:
    field → option) or its variable: a typo in ``EMS_PORT_OFFSET`` is not a traceback."""
    try:
        return cls(**values)
    except SecretFileError as exc:   # a secret given twice, its file unreadable: it says which
        raise usage_error(str(exc)) from None
    except ValidationError as exc:
        errors = exc.errors()
        loc = errors[0].get("loc", ()) if errors else ()
        field = str(loc[0]) if loc else ""
        prefix = str(cls.model_config.get("env_prefix", ""))
        hint = (options or {}).get(field) or ((prefix + field).upper() if field else None)
        # the value is left out: a setting may be a secret (a token, a database password)
        first = {**errors[0], "loc": loc[1:]} if errors else {}
        raise usage_error(validation_summary([first, *errors[1:]]), hint) from None


def data_dir_checked(path: Path, hint: str = "--data-dir", *, write: bool = True) -> Path:
    """``path`` if it is (or can become) a directory this process writes into, else a usage
    error: it is a file, lies under a file, or (``write``) cannot be written. Nothing is
    created here; the command makes the directory when it first writes."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise usage_error(f"{p} is a file, not a directory", hint)
    probe = p
    while not probe.exists() and probe.parent != probe:   # the nearest existing ancestor
        probe = probe.parent
    if not probe.is_dir():
        raise usage_error(f"{p}: {probe} is a file, not a directory", hint)
    if write and not os.access(probe, os.W_OK | os.X_OK):
        raise usage_error(f"{p}: {probe} is not writable", hint)
    return p


def data_dir_of(option: Path | None, settings: BaseSettings, *, write: bool = True,
                hint: str = "--data-dir") -> Path:
    """The data directory of a command: the option (``hint``) if given, else
    ``EMS_DATA_DIR`` (``settings.data_dir``), checked by :func:`data_dir_checked` under that
    name."""
    if option is not None:
        return data_dir_checked(option, hint, write=write)
    return data_dir_checked(settings.data_dir, "EMS_DATA_DIR", write=write)  # type: ignore[attr-defined]


def building_checked(path: Path | str | None, hint: str = "EMS_BUILDING_FILE") -> Building:
    """The building description at ``path`` (the shipped one for None), or a usage error in
    one line: the file is missing or unreadable, not YAML, not a mapping, or its first bad
    field (and the count of others)."""
    from shared.building import load_building

    try:
        return load_building(path)
    except InvalidInput as exc:
        raise usage_error(exc.detail, hint) from None


def day_of(text: str, hint: str = "--start") -> date:
    """``YYYY-MM-DD`` as a date, or a usage error (a time of day, a week date or ``20230601``
    is refused: a run starts at a local midnight)."""
    if not _DAY_RE.match(text):
        raise usage_error(f"{text!r} is not a day YYYY-MM-DD", hint)
    try:
        return date.fromisoformat(text)
    except ValueError as exc:
        raise usage_error(f"{text!r} is not a day: {exc}", hint) from None


def run_id_checked(run_id: str, hint: str) -> str:
    """``run_id`` if the datastore could hold it, else a usage error (it is never sent, nor
    made part of a path)."""
    if not RUN_ID_RE.match(run_id) or set(run_id) == {"."}:   # "..": a folder, not a run
        raise usage_error(f"{run_id!r} is not a run id (letters, digits, '_', '.', '-'; at "
                          f"most {MAX_RUN_ID})", hint)
    return run_id
