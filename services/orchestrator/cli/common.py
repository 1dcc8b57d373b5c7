"""What the orchestrator's commands share: the consoles, exit codes, the ``--data-dir``
option, the settings with a command's options checked, a domain error as one line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from services.orchestrator.settings import OrchestratorSettings
from shared.cli_input import data_dir_of, error_line, settings_or_usage_error
from shared.errors import EmsError


def _out() -> Console:
    # Built per command, so the terminal's width (COLUMNS) at call time counts.
    return Console()


def _err() -> Console:
    return Console(stderr=True, soft_wrap=True)


EXIT_NOT_READY = 1
EXIT_ERROR = 2
EXIT_NOT_RUNNING = 3

DataDir = Annotated[
    Path | None,
    typer.Option("--data-dir", help="data directory (default: EMS_DATA_DIR or ./var)"),
]


# the options of these commands that set a settings field: a bad value names the option
_OPTION_OF = {"database_url": "--database-url", "host": "--host",
              "ready_timeout_s": "--timeout", "stop_timeout_s": "--timeout"}


def _settings(data_dir: Path | None = None, *, write: bool = False,
              **overrides: object) -> OrchestratorSettings:
    """The ``EMS_*`` settings with the command's options, checked before anything starts: a
    bad variable or option, or a data directory that is a file (or, ``write``, cannot be
    written), is a one-line usage error."""
    changes = {k: v for k, v in overrides.items() if v is not None}
    base = settings_or_usage_error(OrchestratorSettings, _OPTION_OF, **changes)
    checked = data_dir_of(data_dir, base, write=write)
    return base.model_copy(update={"data_dir": checked}) if data_dir is not None else base


def _fail(exc: EmsError, code: int = EXIT_ERROR) -> typer.Exit:
    error_line(exc.detail)
    return typer.Exit(code)
