"""Every refused input of the ``ems`` commands is one line on stderr with exit code 2, found
before any service starts (issue 26 item 6); run ids of partial runs carry their first day.

The commands run in-process through the real top-level app (``services.cli.make_app``) with
every way of starting a service replaced by a guard that fails the test: a case passes only
if the command stopped before it reached one.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from datetime import date, datetime
from pathlib import Path
from types import SimpleNamespace
from zoneinfo import ZoneInfo

import pytest
import typer
import yaml
from typer.testing import CliRunner

from services.cli import make_app
from services.orchestrator.cli.run_cli import _spec_of_run, new_run
from services.orchestrator.run.runner import RunOptions
from services.orchestrator.run.scenarios import study_runs
from shared.building import Building, load_building

REPO = Path(__file__).resolve().parents[3]
NARROW = "40"   # COLUMNS: a message that rich wrapped would take several lines at this width


class ServiceStarted(AssertionError):
    """A command reached a service start it should never have reached."""


@pytest.fixture(scope="module")
def app() -> typer.Typer:
    return make_app()


@pytest.fixture
def no_services(monkeypatch: pytest.MonkeyPatch) -> None:
    """Whatever would start or reach a service raises :class:`ServiceStarted`."""
    import uvicorn

    from services.orchestrator.stack import processes

    def guard(*_a: object, **_k: object) -> None:
        raise ServiceStarted("a service (or a process) was started")

    for name in ("start_services", "connect_or_start"):
        monkeypatch.setattr(processes, name, guard)
    monkeypatch.setattr(subprocess, "Popen", guard)
    monkeypatch.setattr(uvicorn, "run", guard)
    for key in [k for k in os.environ if k.startswith("EMS_")]:
        monkeypatch.delenv(key)


@pytest.fixture
def files(tmp_path: Path, building: Building) -> dict[str, str]:
    """Paths the cases refer to as {name}: a file, a directory nobody may write, building
    descriptions that are missing, not YAML, a scalar and invalid in three fields."""
    a_file = tmp_path / "a-file"
    a_file.write_text("not a directory")
    if os.geteuid() == 0:
        # root writes into any mode; procfs refuses even root (and access(2) says so)
        locked = Path("/proc/1")
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
    (tmp_path / "garbage.yaml").write_text("zones: [1, 2\n  site: {")
    (tmp_path / "scalar.yaml").write_text("42\n")
    raw = copy.deepcopy(building.model_dump(mode="json"))
    raw["zones"][2]["c_th_kwh_per_k"] = -5.0           # the first bad field
    raw["zones"][3]["colour"] = "red"                  # and two more
    raw["plant"]["p_chp_max_kw"] = "lots"
    (tmp_path / "invalid.yaml").write_text(yaml.safe_dump(raw))
    (tmp_path / "backup").mkdir()
    return {"tmp": str(tmp_path), "file": str(a_file), "locked": str(locked),
            "var": str(tmp_path / "var"), "missing": str(tmp_path / "missing.yaml"),
            "garbage": str(tmp_path / "garbage.yaml"), "scalar": str(tmp_path / "scalar.yaml"),
            "invalid": str(tmp_path / "invalid.yaml")}


SECRET = "s3cr3t-pw"

# (command line, environment, what the one line says); {name} are the `files` fixture's paths.
# Every command that takes --data-dir gets "{var}", a directory that must still not exist
# afterwards.
CASES: list[tuple[str, dict[str, str], str]] = [
    # ems run
    ("run --year 1800", {}, "a run in 1800 reads the data sets of 1799–1801"),
    ("run --year 2099", {}, "reads the data sets of 2098–2100"),   # the horizon's 1 Jan 2100
    ("run --year 2023 --start 2022-06-01", {}, "2022-06-01 is not in 2023"),
    ("run --start 2023-13-40", {}, "month must be in 1..12"),
    ("run --start 2023-06-01T12:00", {}, "is not a day YYYY-MM-DD"),
    ("run --days 0", {}, "'--days'"),
    ("run --days 400", {}, "'--days'"),
    ("run --scenario S9", {}, "unknown scenario 'S9'"),
    ("run --option load_grow:pct_per_year=3", {}, "unknown data-set option 'load_grow'"),
    ("run --option server_rack:zone=hall_a,kw=15,from=2022-09", {}, "not a server zone"),
    ("run --seed -1", {}, "'--seed'"),
    ("run --quick --days 3", {}, "--quick is the quick study's period"),
    ("run --resume ../S0-2023", {}, "is not a run id"),
    ("run --resume S0-2023-full-synthetic-seed42 --option load_growth:pct_per_year=3", {},
     "a resumed run keeps its data set"),
    ("run --data-dir {file}", {}, "--data-dir: {file} is a file, not a directory"),
    ("run --data-dir {file}/sub", {}, "{file} is a file, not a directory"),
    ("run --data-dir {locked}/var", {}, "{locked} is not writable"),
    ("run", {"EMS_DATA_DIR": "{file}"}, "EMS_DATA_DIR: {file} is a file"),
    ("run", {"EMS_BUILDING_FILE": "{missing}"}, "building file {missing}: no such file"),
    ("run", {"EMS_BUILDING_FILE": "{garbage}"}, "not valid YAML"),
    ("run", {"EMS_BUILDING_FILE": "{scalar}"}, "holds a number, not a building description"),
    ("run", {"EMS_BUILDING_FILE": "{invalid}"},
     "zones[2].c_th_kwh_per_k: Input should be greater than 0 (and 2 more errors)"),
    ("run", {"EMS_BUILDING_FILE": "{tmp}"}, "is a directory"),
    ("run", {"EMS_PORT_OFFSET": "-5"}, "EMS_PORT_OFFSET: Input should be greater than"),
    # ems study
    ("study --quick --seeds 42,x", {}, "integers separated by commas"),
    ("study --quick --seeds 42,42", {}, "names a seed twice"),
    ("study --quick --seed -3", {}, "'--seed'"),
    ("study --quick --workers 0", {}, "'--workers'"),
    ("study --quick --option load_grow:pct_per_year=3", {}, "unknown data-set option"),
    ("study --quick --executor spark", {}, "'spark' is not one of"),
    ("study --quick --data-dir {file}", {}, "{file} is a file"),
    ("study --quick --out {file}", {}, "--out: {file} is a file"),
    ("study --quick", {"EMS_BUILDING_FILE": "{scalar}"}, "holds a number"),
    # ems up
    ("up --data-dir {file}", {}, "{file} is a file, not a directory"),
    ("up --data-dir {locked}/var", {}, "is not writable"),
    ("up", {"EMS_BUILDING_FILE": "{invalid}"}, "zones[2].c_th_kwh_per_k"),
    ("up", {"EMS_BUILDING_FILE": "{garbage}"}, "not valid YAML"),
    ("up --database-url nonsense", {}, "not an SQLAlchemy URL"),
    (f"up --database-url nosuchdb://ems:{SECRET}@db/x", {}, "no SQLAlchemy dialect 'nosuchdb'"),
    ("up --timeout -1", {}, "--timeout: Input should be greater than 0"),
    # ems serve
    ("serve nope", {}, "unknown service 'nope'"),
    ("serve twin --port 0", {}, "'--port'"),
    ("serve controller --log-level loud", {}, "'loud' is not one of"),
    ("serve twin", {"EMS_BUILDING_FILE": "{scalar}"}, "holds a number"),
    ("serve datastore", {"EMS_DATA_DIR": "{file}"}, "EMS_DATA_DIR: {file} is a file"),
    ("serve gateway", {"EMS_BUILDING_FILE": "{missing}"}, "no such file"),
    ("serve estimator", {"EMS_HTTP_TIMEOUT_S": "soon"}, "EMS_HTTP_TIMEOUT_S: Input should be"),
    # ems data
    ("data build --year 1800", {}, "1800 is outside the data sets' years 2001–2099"),
    ("data build --year 2023 --seed -1", {}, "'--seed'"),
    ("data build --year 2023 --option load_grow:pct_per_year=3", {}, "unknown data-set option"),
    ("data build --year 2023 --data-dir {file}", {}, "{file} is a file"),
    ("data build --year 2023", {"EMS_BUILDING_FILE": "{garbage}"}, "not valid YAML"),
    ("data show synthetic-seed42 2023 --data-dir {file}", {}, "{file} is a file"),
    # ems building-demo
    ("building-demo --start 1800-01-16", {}, "1800 is outside the data sets' years"),
    ("building-demo --start 2023-02-30", {}, "day is out of range for month"),
    ("building-demo --protocol knx", {}, "'knx' is not modbus, opcua or bacnet"),
    ("building-demo --speed 0", {}, "0 is not a speed"),
    ("building-demo --hours 0.1", {}, "'--hours'"),
    ("building-demo --data-dir {file}", {}, "{file} is a file"),
    ("building-demo", {"EMS_BUILDING_FILE": "{invalid}"}, "zones[2].c_th_kwh_per_k"),
    # ems report
    ("report ../S0-2023", {}, "is not a run id"),
    ("report S0-2023 --source guess", {}, "'guess' is not prediction or residual"),
    ("report S0-2023 --data-dir {file}", {}, "{file} is a file"),
    ("report S0-2023 --out {file}", {}, "--out: {file} is a file"),
    ("report S0-2023", {"EMS_BUILDING_FILE": "{scalar}"}, "holds a number"),
    # the other commands that take a data directory, a year or a building description
    ("vbuilding --year 2100", {}, "2100 is outside the data sets' years"),
    ("vbuilding --protocol knx", {}, "'knx' is not modbus, opcua or bacnet"),
    ("vbuilding --port 70000", {}, "--port"),
    ("vbuilding", {"EMS_DATA_DIR": "{file}"}, "EMS_DATA_DIR: {file} is a file"),
    ("vbuilding", {"EMS_BUILDING_FILE": "{garbage}"}, "not valid YAML"),
    ("building design-loads --years 1800", {}, "1800 is outside the data sets' years"),
    ("building design-loads --data-dir {file}", {}, "{file} is a file"),
    ("identify --run ../x --train 2023-01-08..2023-02-05 --validate 2023-02-05..2023-02-19", {},
     "is not a run id"),
    ("compare S0-2023 --data-dir-b {file}", {}, "--data-dir-b: {file} is a file"),
    ("status --data-dir {file}", {}, "{file} is a file"),
    ("down --data-dir {file}", {}, "{file} is a file"),
    ("backup {file}", {}, "DEST: {file} is a file"),
    ("restore {tmp}/no-backup --data-dir {var}", {}, "is not a directory `ems backup` wrote"),
]


def _ids() -> list[str]:
    out = []
    for argv, env, _ in CASES:
        words = argv.split()
        tag = "-".join(w for w in words[:3] if not w.startswith("{"))
        out.append(tag + ("-" + "-".join(env) if env else ""))
    return out


@pytest.mark.parametrize(("argv", "env", "says"), CASES, ids=_ids())
def test_refused_input_is_one_line_and_exit_2(app: typer.Typer, no_services: None,
                                              files: dict[str, str], argv: str,
                                              env: dict[str, str], says: str) -> None:
    args = [w.format(**files) for w in argv.split()]
    if "--data-dir" not in argv and "EMS_DATA_DIR" not in env and args[0] not in (
            "serve", "backup"):
        args += ["--data-dir", files["var"]]   # a directory that must not appear
    environ = {k: v.format(**files) for k, v in env.items()}
    result = CliRunner().invoke(app, args, env={"COLUMNS": NARROW, **environ})
    assert isinstance(result.exception, SystemExit), result.exception   # not ServiceStarted
    assert result.exit_code == 2, result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert result.stdout == ""
    assert "Traceback" not in result.output
    assert ": error: " in lines[0], lines[0]
    assert says.format(**files) in lines[0], lines[0]
    assert SECRET not in result.output
    assert not Path(files["var"]).exists()   # nothing was created


def test_the_guard_catches_a_command_that_would_start_the_stack(
        app: typer.Typer, no_services: None, tmp_path: Path) -> None:
    """The control for the table: valid arguments reach the stack, and the guard stops them."""
    result = CliRunner().invoke(app, ["run", "--days", "1", "--data-dir", str(tmp_path)])
    assert isinstance(result.exception, ServiceStarted)


def test_the_ems_entry_point_prints_one_line(tmp_path: Path) -> None:
    """``python -m services.cli`` (what the ``ems`` script runs): the same line, exit 2."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMS_")}
    done = subprocess.run([sys.executable, "-m", "services.cli", "run", "--year", "1800",
                           "--data-dir", str(tmp_path / "var")], capture_output=True,
                          text=True, env={**env, "COLUMNS": NARROW}, timeout=120, cwd=REPO)
    assert done.returncode == 2
    assert done.stdout == ""
    assert done.stderr.splitlines() == [
        "python -m services.cli run: error: Invalid value for --year: a run in 1800 reads the "
        "data sets of 1799–1801 (its warm-up and forecast horizon included); they exist for "
        "2001–2099"]
    assert not (tmp_path / "var").exists()


# -- run ids ---------------------------------------------------------------------------------


def test_a_run_from_a_day_has_the_day_with_its_year_in_its_id(building: Building) -> None:
    spec, options = new_run("S0", 2023, building, "synthetic-seed42", seed=42, days=30,
                            start=date(2023, 6, 1))
    assert options.run_id(spec) == "S0-2023-20230601-30d-synthetic-seed42"
    berlin = ZoneInfo("Europe/Berlin")
    assert spec.period.start_local == datetime(2023, 6, 1, tzinfo=berlin)
    assert spec.period.end_local == datetime(2023, 7, 1, tzinfo=berlin)
    assert spec.period.n_steps == (7 + 30) * 48   # 7 warm-up days, no DST change in June
    # another year from the same day: another id (the old tag 0601-30d gave both one)
    spec_b, options_b = new_run("S0", 2022, building, "synthetic-seed42", seed=42, days=30,
                                start=date(2022, 6, 1))
    assert options_b.run_id(spec_b) == "S0-2022-20220601-30d-synthetic-seed42"
    spec_c, options_c = new_run("S1", 2023, building, "synthetic-seed42", seed=42, days=14)
    assert options_c.run_id(spec_c) == "S1-2023-20230101-14d-synthetic-seed42"


def test_full_and_quick_run_ids_are_unchanged(building: Building) -> None:
    full, full_opts = new_run("S0", 2023, building, "synthetic-seed42", seed=42)
    assert full_opts.run_id(full) == "S0-2023-full-synthetic-seed42"
    quick, quick_opts = new_run("S2", 2022, building, "synthetic-seed42", seed=42, quick=True)
    assert quick_opts.run_id(quick) == "S2-2022-quick-synthetic-seed42"
    # the quick study's ids as its shipped report lists them
    listed = (REPO / "docs/study-quick/versions.csv").read_text().splitlines()[1:]
    ids = [RunOptions(seed=42, tag="quick").run_id(s) for s in study_runs(building, quick=True)]
    assert sorted(ids) == sorted(line.split(",")[0] for line in listed)


@pytest.mark.parametrize(("year", "warmup_days", "ok"), [
    (2001, 7.0, False),    # the warm-up reads 2000, before the first data set
    (2001, 0.0, True),     # no warm-up: 2001 and the horizon into 2002
    (2002, 7.0, True),
    (2098, 7.0, True),
    (2099, 7.0, False),    # the last steps' horizon reads 1 January 2100
])
def test_a_run_s_years_are_the_data_sets_years(building: Building, year: int,
                                               warmup_days: float, ok: bool) -> None:
    def make() -> object:
        return new_run("S0", year, building, "synthetic-seed42", seed=42, days=365,
                       start=date(year, 1, 1), warmup_days=warmup_days)

    if ok:
        make()
    else:
        with pytest.raises(typer.BadParameter, match="they exist for 2001–2099"):
            make()


def test_resume_rebuilds_an_old_run_id(building: Building) -> None:
    """A run made before the ids had the year (tag ``0601-30d``) resumes under its own id:
    the tag comes back from the run's stored config."""
    old_id = "S0-2023-0601-30d-synthetic-seed42"
    record = SimpleNamespace(
        scenario="S0", year=2023, dataset="synthetic-seed42",
        config={"start_local": "2023-06-01T00:00:00+02:00",
                "end_local": "2023-07-01T00:00:00+02:00", "warmup_days": 7.0, "seed": 42,
                "tag": "0601-30d"})
    clients = SimpleNamespace(datastore=SimpleNamespace(get_run=lambda run_id: record))
    spec, options = _spec_of_run(clients, old_id, building)   # type: ignore[arg-type]
    assert options.run_id(spec) == old_id
    assert spec.period.n_steps == (7 + 30) * 48


def test_a_building_file_error_names_the_first_field_and_counts_the_others(
        files: dict[str, str]) -> None:
    from shared.errors import InvalidInput

    with pytest.raises(InvalidInput) as err:
        load_building(files["invalid"])
    assert err.value.detail == (f"building file {files['invalid']}: zones[2].c_th_kwh_per_k: "
                                "Input should be greater than 0 (and 2 more errors)")
