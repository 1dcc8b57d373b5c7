"""The ``ems`` command: one typer app; each area adds its sub-commands here."""

from __future__ import annotations

import sys

import typer

from shared.cli_input import OneLineErrors


def make_app() -> typer.Typer:
    """The ``ems`` app with every area's commands; a usage error anywhere in it is one line
    on stderr and exit code 2 (:class:`shared.cli_input.OneLineErrors`)."""
    app = typer.Typer(cls=OneLineErrors, no_args_is_help=True,
                      help="resEMS: residual-augmented MPC for buildings, as REST services.")
    _register(app)
    return app


def _register(app: typer.Typer) -> None:
    # Imported lazily so `ems --help` stays fast; a broken area is reported on stderr and
    # does not hide the others.
    try:
        from shared.boundary.cli import app as data_app
    except ImportError as exc:
        print(f"ems: `ems data` unavailable: {exc}", file=sys.stderr)
    else:
        app.add_typer(data_app, name="data", help="Build, import and inspect boundary data sets.")

    from services.orchestrator.cli.main import register as register_orchestrator

    register_orchestrator(app)

    try:
        from services.twin.field.cli import register as register_vbuilding
    except ImportError as exc:
        print(f"ems: `ems vbuilding` unavailable: {exc}", file=sys.stderr)
    else:
        register_vbuilding(app)

    from services.orchestrator.cli.demo_cli import register as register_demo

    register_demo(app)

    try:
        from services.gateway.cli import register as register_gateway
    except ImportError as exc:
        print(f"ems: `ems gateway` unavailable: {exc}", file=sys.stderr)
    else:
        register_gateway(app)


def main() -> None:
    make_app()()


if __name__ == "__main__":
    main()
