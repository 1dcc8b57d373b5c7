"""`ems run` refuses bad arguments before it touches any service."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from services.orchestrator.run_cli import register


@pytest.fixture
def app() -> typer.Typer:
    a = typer.Typer()
    register(a)
    return a


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--scenario", "S9"], "unknown scenario 'S9'"), (["--start", "2023-13-40"], "month")],
)
def test_bad_arguments_are_usage_errors(app: typer.Typer, tmp_path, args: list[str],
                                        message: str) -> None:
    result = CliRunner().invoke(app, ["run", *args, "--data-dir", str(tmp_path)])
    assert result.exit_code == 2
    assert message in result.output
    assert not (tmp_path / "ems-up.json").exists()   # no services were started
