"""The ``ems`` command: one typer app; each area adds its sub-commands here."""

from __future__ import annotations

import typer

app = typer.Typer(help="resEMS: residual-augmented MPC for buildings, as REST services.",
                  no_args_is_help=True)


def _register() -> None:
    # Imported lazily so `ems --help` stays fast and a broken area does not hide the others.
    from shared.boundary.cli import app as data_app

    app.add_typer(data_app, name="data", help="Build, import and inspect boundary data sets.")


def main() -> None:
    _register()
    app()
