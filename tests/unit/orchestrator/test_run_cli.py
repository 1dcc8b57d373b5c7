"""`ems run` refuses bad arguments before it touches any service; its progress display."""

from __future__ import annotations

import io
from dataclasses import replace
from datetime import UTC, datetime, timedelta

import pytest
import typer
from rich.console import Console
from rich.progress import Progress
from typer.testing import CliRunner

from services.orchestrator.cli.run_cli import (
    LineProgress,
    RunProgress,
    check_run_ids,
    dataset_of,
    register,
    study_dir_name,
)
from services.orchestrator.run.runner import StepProgress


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


@pytest.mark.parametrize("command", ["run", "study"])
@pytest.mark.parametrize(
    ("option", "message"),
    [("load_grow:pct_per_year=3", "unknown data-set option 'load_grow'"),
     ("server_rack:zone=hall_a,kw=15,from=2022-09", "not a server zone")],
)
def test_bad_data_set_options_are_usage_errors(app: typer.Typer, tmp_path, command: str,
                                               option: str, message: str) -> None:
    result = CliRunner().invoke(app, [command, "--option", option, "--data-dir", str(tmp_path)])
    assert result.exit_code == 2
    assert message in " ".join(result.output.replace("│", " ").split())
    assert not (tmp_path / "ems-up.json").exists()


def test_data_set_options_name_the_data_set_and_the_report(app: typer.Typer) -> None:
    from shared.building import load_building

    building = load_building()
    name = dataset_of(42, ["server_rack:zone=server_1,kw=15,from=2022-09",
                           "load_growth:pct_per_year=3"], building)
    assert name == "synthetic-seed42.lg3.sr1x15-2022-09"
    assert dataset_of(42, None, building) == "synthetic-seed42"
    assert study_dir_name(True, name) == "study-quick.lg3.sr1x15-2022-09"
    assert study_dir_name(False, "synthetic-seed42") == "study"
    assert study_dir_name(True, "synthetic-seed42", oracle=True) == "study-quick.oracle"
    assert study_dir_name(True, "synthetic-seed42", identified=True) == "study-quick.identified"
    assert study_dir_name(False, "synthetic-seed42", True, True) == "study.oracle.identified"
    check_run_ids(["S0-2023-quick-" + name])
    with pytest.raises(typer.BadParameter, match="more than 64"):
        check_run_ids(["S0-2023-0101-365d-synthetic-seed42.lg2p5b2022.sp2022-09h13-21.sr1x1"])


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _steps(run_id: str, n_steps: int) -> list[StepProgress]:
    t0 = datetime(2023, 1, 1, tzinfo=UTC)
    return [StepProgress(run_id, k, n_steps, t0 + timedelta(minutes=30 * k), 12.5)
            for k in range(1, n_steps + 1)]


def test_line_progress_prints_first_every_interval_and_last_step() -> None:
    out = Console(file=io.StringIO(), width=200)
    clock = FakeClock()
    progress = LineProgress(out, tz="Europe/Berlin", every_s=60.0, clock=clock)
    for p in _steps("S0-2023", 100):
        clock.t += 1.0          # one step a second: a line at steps 1, 61 and 100
        progress(p)
    lines = out.file.getvalue().splitlines()
    assert [line.split(":")[1].split()[1] for line in lines] == ["1/100", "61/100", "100/100"]
    assert lines[-1] == "S0-2023: step 100/100 (100.0 %), 2023-01-03 03:00, 12.5 steps/s"


def test_line_progress_keeps_a_clock_per_run() -> None:
    out = Console(file=io.StringIO(), width=200)
    progress = LineProgress(out, every_s=60.0, clock=FakeClock())
    for a, b in zip(_steps("A", 5), _steps("B", 5), strict=True):
        progress(a)
        progress(b)
    lines = out.file.getvalue().splitlines()
    assert [line.split(":")[0] for line in lines] == ["A", "B", "A", "B"]   # first and last


def test_bar_progress_redraws_at_most_every_interval() -> None:
    clock = FakeClock()
    bar = Progress(console=Console(file=io.StringIO()), auto_refresh=False)
    progress = RunProgress(bar, tz="Europe/Berlin", every_s=0.25, clock=clock)
    seen: list[float] = []
    for p in _steps("S1-2022", 10):
        clock.t += 0.1
        progress(p)
        seen.append(bar.tasks[0].completed)
    # drawn at steps 1, 4 (0.3 s later), 7 and the last one
    assert seen == [1, 1, 1, 4, 4, 4, 7, 7, 7, 10]
    assert bar.tasks[0].fields["sim"] == "2023-01-01 06:00"


def test_a_wait_is_shown_at_once_in_the_bar_and_every_10_s_in_lines() -> None:
    clock = FakeClock()
    bar = Progress(console=Console(file=io.StringIO()), auto_refresh=False)
    progress = RunProgress(bar, every_s=0.25, clock=clock)
    step, wait = _steps("S2-2023", 3)[1], "waiting for the estimator (3 of 300 s)"
    progress(step)
    progress(replace(step, note=wait))
    assert bar.tasks[0].fields["sim"] == f"step 2: {wait}"
    out = Console(file=io.StringIO(), width=200)
    lines = LineProgress(out, every_s=60.0, clock=clock)
    for _ in range(25):   # a note every second for 25 s: printed at 0, 10 and 20 s
        lines(replace(step, note=wait))
        clock.t += 1.0
    assert out.file.getvalue().splitlines() == [f"S2-2023: step 2/3: {wait}"] * 3


def test_degraded_steps_are_printed_as_a_table_or_none(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.orchestrator.cli import run_cli
    from services.orchestrator.run.runner import DegradedStep

    out = Console(file=io.StringIO(), width=200)
    monkeypatch.setattr(run_cli, "console", out)
    run_cli.print_degraded([])
    run_cli.print_degraded([DegradedStep("S2-2023-quick", 1872, ("estimator_unavailable: x",
                                                                "solver_failed: y"))])
    text = out.file.getvalue()
    assert text.startswith("no degraded steps\n") and "1 degraded steps" in text
    assert "S2-2023-quick" in text and "1872" in text
    assert "estimator_unavailable: x; solver_failed: y" in text


def test_run_and_study_take_allow_degraded(app: typer.Typer) -> None:
    runner = CliRunner()
    for command in ("run", "study"):
        shown = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"}).output
        assert "--allow-degraded" in shown, shown


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--seeds", "42,x"], "integers separated by commas"),
     (["--seeds", "42,42"], "names a seed twice"),
     (["--executor", "ray"], "EMS_DATABASE_URL"),
     (["--executor", "spark"], "'spark' is not one of")],
)
def test_bad_study_arguments_are_usage_errors(app: typer.Typer, tmp_path, args: list[str],
                                              message: str,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """Refused before any service starts: no stack, no data directory contents."""
    if "ray" in args:
        pytest.importorskip("ray")
    monkeypatch.delenv("EMS_DATABASE_URL", raising=False)
    result = CliRunner().invoke(app, ["study", "--quick", *args, "--data-dir", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.replace("│", " ").split())
    assert not (tmp_path / "logs").exists()
