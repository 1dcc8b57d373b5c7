"""``ems run`` and ``ems study`` (DESIGN §6, §8): the SiL loop with progress, resume, report.

Both use the services ``ems up`` started (its state file), else the ``EMS_*_URL`` services if
they answer, else they start a stack themselves for the duration of the command.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from collections.abc import Callable, Iterator
from datetime import date, datetime, timedelta
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated
from zoneinfo import ZoneInfo

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from services.orchestrator.settings import OrchestratorSettings
from shared.boundary.options import OPTION_HELP

if TYPE_CHECKING:
    from services.orchestrator.run.runner import (
        DegradedStep,
        ProgressFn,
        RunOptions,
        StackClients,
        StepProgress,
    )
    from services.orchestrator.run.scenarios import RunSpec
    from services.orchestrator.study.study import StudyOutcome
from shared.building import Building
from shared.cli_input import (
    EXIT_USAGE,
    MAX_RUN_ID,
    SEED_MAX,
    building_checked,
    data_dir_checked,
    data_dir_of,
    day_of,
    error_line,
    run_id_checked,
    settings_or_usage_error,
    usage_error,
)
from shared.errors import EmsError

console = Console()
err_console = Console(stderr=True)

DataDir = Annotated[
    Path | None, typer.Option("--data-dir", help="data directory (default: EMS_DATA_DIR or ./var)")
]
DatasetOptionFlags = Annotated[
    list[str] | None,
    typer.Option("--option", help="data-set option (as `ems data build`, off by default; "
                                  "the run uses the data set its name gives): " + OPTION_HELP)]
AllowDegraded = Annotated[bool, typer.Option(
    "--allow-degraded",
    help="accept degraded steps: the controller's cycles degrade as a building's do (ε̃ = 0 "
         "while the estimator is away, …) and every degraded step is listed. Without it a "
         "step waits for a service it needs (up to EMS_SERVICE_WAIT_S) and a degraded step "
         "is an error, so the result never depends on an outage")]


class Executor(StrEnum):
    """Where ``ems study`` runs its runs."""

    local = "local"   # threads on this machine, one stack (the default)
    ray = "ray"       # Ray tasks, one stack per run on its node, one shared database


class ModelChoice(StrEnum):
    """The controller's model in ``ems study --model``."""

    nominal = "nominal"        # the building description's (the twin's) parameters
    identified = "identified"  # also S0i, S1i: parameters identified from the S0 run of Y−1


def dataset_of(seed: int, option: list[str] | None, building: Building) -> str:
    """The data-set name of SEED with the ``--option`` flags (a usage error if bad)."""
    from shared.boundary.cli import parse_option_flags
    from shared.boundary.store import dataset_name

    try:
        return dataset_name(seed, parse_option_flags(option, building))
    except EmsError as exc:
        raise typer.BadParameter(exc.detail, param_hint="--option") from None


def check_run_ids(run_ids: list[str]) -> None:
    """Run ids hold the data-set name; one too long for the stores is a usage error now,
    not a failed request after the services started."""
    for run_id in run_ids:
        if len(run_id) > MAX_RUN_ID:
            raise typer.BadParameter(f"run id {run_id!r} is {len(run_id)} characters, more than "
                                     f"{MAX_RUN_ID}: use fewer or shorter data-set options",
                                     param_hint="--option")


@contextlib.contextmanager
def connected(settings: OrchestratorSettings) -> Iterator[OrchestratorSettings]:
    """Settings that point at a running stack (``processes.connect_or_start``)."""
    from services.orchestrator.stack.processes import connect_or_start

    # SIGTERM (`kill`, a supervisor) unwinds like Ctrl-C, so a stack started here is stopped
    # and the run can be resumed; the default handler would leave the services orphaned.
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        stack = connect_or_start(settings)
    except EmsError as exc:   # a stack that is not all there, a port taken, a service dead
        error_line(exc.detail)
        raise typer.Exit(EXIT_USAGE) from None
    if stack.started:
        console.print("started the services for this command (`ems up` keeps them running)")
    try:
        yield settings.model_copy(update=stack.settings_update())
    finally:
        stack.close()


@contextlib.contextmanager
def shared_datastore(settings: OrchestratorSettings) -> Iterator[OrchestratorSettings]:
    """Settings that point at a datastore of this process on the study's shared database
    (the Ray executor's reader for the report; it also brings the database's schema up to
    date before any node writes to it)."""
    from services.orchestrator.stack.processes import (
        ServiceSpec,
        free_ports,
        start_services,
        stop_services,
    )

    signal.signal(signal.SIGTERM, _interrupt)
    handles = start_services(settings, specs=[ServiceSpec.default("datastore", free_ports(1)[0])],
                             write_state=False)
    try:
        yield settings.model_copy(update={"api_token": handles.api_token,
                                          "api_token_file": handles.token_file,
                                          **handles.client_urls().model_dump()})
    finally:
        stop_services(handles)


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


class _Throttle:
    """Per run: due at the first step, then once every ``every_s`` seconds, and at the last."""

    def __init__(self, every_s: float, clock: Callable[[], float]) -> None:
        self.every_s = every_s
        self.clock = clock
        self.shown: dict[str, float] = {}

    def due(self, p: StepProgress) -> bool:
        now = self.clock()
        last = self.shown.get(p.run_id)
        if last is not None and now - last < self.every_s and p.step < p.n_steps:
            return False
        self.shown[p.run_id] = now
        return True


class RunProgress:
    """One rich progress bar per run: steps, simulated date, steps per second.

    A bar is redrawn at most every ``every_s`` seconds per run (and at a run's last step):
    updating rich on every step cost the orchestrator a sixth of its CPU time.
    """

    def __init__(self, progress: Progress, *, tz: str = "UTC", every_s: float = 0.25,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.progress = progress
        self.tz = ZoneInfo(tz)
        self.throttle = _Throttle(every_s, clock)
        self.tasks: dict[str, TaskID] = {}

    def __call__(self, p: StepProgress) -> None:
        if p.run_id not in self.tasks:
            self.tasks[p.run_id] = self.progress.add_task(p.run_id, total=p.n_steps, sim="", rate="")
        if p.note is not None:   # a wait is shown at once, and until the step goes through
            self.progress.update(self.tasks[p.run_id], sim=f"step {p.step}: {p.note}")
            return
        if self.throttle.due(p):
            self.progress.update(self.tasks[p.run_id], completed=p.step,
                                 sim=f"{p.time_utc.astimezone(self.tz):%Y-%m-%d %H:%M}",
                                 rate=f"{p.steps_per_s:5.1f}")


class LineProgress:
    """Progress as plain lines, for logs and pipes where a redrawn bar never shows.

    A line per run at its first step, then every ``every_s`` seconds, and at its last step.
    """

    def __init__(self, out: Console, *, tz: str = "UTC", every_s: float = 60.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.out = out
        self.tz = ZoneInfo(tz)
        self.throttle = _Throttle(every_s, clock)
        self.notes = _Throttle(min(every_s, 10.0), clock)

    def __call__(self, p: StepProgress) -> None:
        if p.note is not None:
            if self.notes.due(p):
                self.out.print(f"{p.run_id}: step {p.step}/{p.n_steps}: {p.note}",
                               highlight=False, soft_wrap=True)
            return
        if self.throttle.due(p):
            self.out.print(f"{p.run_id}: step {p.step}/{p.n_steps} "
                           f"({100 * p.step / max(p.n_steps, 1):.1f} %), "
                           f"{p.time_utc.astimezone(self.tz):%Y-%m-%d %H:%M}, "
                           f"{p.steps_per_s:.1f} steps/s",
                           highlight=False, soft_wrap=True)


@contextlib.contextmanager
def step_progress(tz: str) -> Iterator[ProgressFn]:
    """Bars on a terminal, else a line per run and minute (``ems study > log`` shows progress).

    Simulated times are shown in ``tz``, the building's timezone.
    """
    if not console.is_terminal:
        yield LineProgress(console, tz=tz)
        return
    with Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[sim]}"), TextColumn("{task.fields[rate]} steps/s"),
        TimeElapsedColumn(), console=console, refresh_per_second=4,
    ) as bar:
        yield RunProgress(bar, tz=tz)


def _settings(data_dir: Path | None, *, write: bool = True,
              hint: str = "--data-dir") -> OrchestratorSettings:
    """The ``EMS_*`` settings with ``--data-dir``, checked: a bad variable, or a data directory
    that is a file or cannot be written, is a usage error before any service starts."""
    s = settings_or_usage_error(OrchestratorSettings)
    checked = data_dir_of(data_dir, s, write=write, hint=hint)
    return s.model_copy(update={"data_dir": checked}) if data_dir is not None else s


def new_run(scenario: str, year: int, building: Building, dataset: str, *, seed: int,
            quick: bool = False, days: int | None = None, start: date | None = None,
            warmup_days: float = 7.0) -> tuple[RunSpec, RunOptions]:
    """The spec and options of a new ``ems run``, or a usage error: a first day outside the
    run's year, or a period whose data (warm-up and forecast horizon included) lie outside
    the years a data set has.

    The run id's tag says the period: ``full`` (the year), ``quick`` (the quick study's), or
    the first day with its year and the days (``20230601-30d``), so two runs of one year from
    different days, or of different years from the same day, never share an id.
    """
    from services.orchestrator.run.runner import RunOptions
    from services.orchestrator.run.scenarios import Period, RunSpec, quick_period, year_period
    from shared.boundary.store import DATASET_YEARS, span_years

    tz = ZoneInfo(building.site.timezone)
    if quick and (days is not None or start is not None):
        raise usage_error("--quick is the quick study's period: leave --start and --days out",
                          "--quick")
    if start is not None and start.year != year:
        raise usage_error(f"{start} is not in {year}: a run's first evaluated day lies in its "
                          "year (--year)", "--start")
    if quick:
        period, tag = quick_period(year, building), "quick"
    elif days is not None or start is not None:
        first = datetime.combine(start or date(year, 1, 1), datetime.min.time(), tzinfo=tz)
        n_days = days if days is not None else 365
        period = Period(first, first + timedelta(days=n_days), warmup_days, building.ocp.ts_s)
        tag = f"{first:%Y%m%d}-{n_days}d"
    else:
        period, tag = year_period(year, building), "full"   # the study's: 7 days of warm-up
    horizon = timedelta(seconds=building.ocp.horizon_steps * building.ocp.ts_s)
    needed = span_years(period.sim_start_utc, period.end_local + horizon, building.site.timezone)
    if needed[0] not in DATASET_YEARS or needed[-1] not in DATASET_YEARS:
        raise usage_error(f"a run in {year} reads the data sets of {needed[0]}–{needed[-1]} "
                          "(its warm-up and forecast horizon included); they exist for "
                          f"{DATASET_YEARS[0]}–{DATASET_YEARS[-1]}", "--year")
    spec = RunSpec(scenario, year, period, dataset)
    options = RunOptions(seed=seed, tag=tag)
    check_run_ids([options.run_id(spec)])
    return spec, options


def print_degraded(steps: list[DegradedStep]) -> None:
    """Every degraded step as a table (run, step, reason), or that there was none."""
    from rich.table import Table

    if not steps:
        console.print("no degraded steps")
        return
    table = Table("run", "step", "reason", title=f"{len(steps)} degraded steps")
    for d in steps:
        table.add_row(d.run_id, str(d.step), "; ".join(d.reasons))
    console.print(table)


def run(
    scenario: Annotated[str, typer.Option(
        help="S0 … S5; SO, SOc: ε̃ from the twin's residual oracle (SOc: comfort only); "
             "S0i, S1i: S0, S1 with the controller model identified from the S0 run of "
             "year − 1 (which must exist, same period options)")] = "S0",
    year: Annotated[int, typer.Option(help="evaluation year (the data sets' years less one "
                                           "at each end: 2002–2098)")] = 2023,
    days: Annotated[int | None, typer.Option(min=1, max=366,
                                             help="only N days (from --start)")] = None,
    start: Annotated[str | None, typer.Option(help="first evaluated day, YYYY-MM-DD (local), "
                                                   "in --year; default 1 January")] = None,
    warmup_days: Annotated[float, typer.Option(min=0, max=30, help="warm-up days")] = 7.0,
    quick: Annotated[bool, typer.Option(help="the quick study's short period")] = False,
    resume: Annotated[str | None, typer.Option(help="continue this run id")] = None,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX,
                                      help="seed of the data set, noise and training")] = 42,
    option: DatasetOptionFlags = None,
    allow_degraded: AllowDegraded = False,
    data_dir: DataDir = None,
) -> None:
    """Run one scenario for one year over REST (resumable: Ctrl-C, then --resume RUN).

    A run over part of a year has an id with its first day, e.g.
    S0-2023-20230601-30d-synthetic-seed42; every bad argument is refused before a service
    starts.
    """
    from services.orchestrator.run.runner import RunDriver, StackClients
    from services.orchestrator.run.scenarios import scenario as scenario_of

    try:
        scenario_of(scenario)
    except ValueError as exc:
        raise usage_error(str(exc), "--scenario") from None
    first_day = day_of(start, "--start") if start is not None else None
    if resume is not None:
        if option:
            raise usage_error("a resumed run keeps its data set: leave --option out", "--option")
        run_id_checked(resume, "--resume")
    settings = _settings(data_dir)
    building = building_checked(settings.building_file)
    dataset = dataset_of(seed, option, building)
    if resume is None:
        spec, options = new_run(scenario, year, building, dataset, seed=seed, quick=quick,
                                days=days, start=first_day, warmup_days=warmup_days)
    with connected(settings) as live:
        clients = StackClients.from_settings(live)
        try:
            if resume is not None:
                spec, options = _spec_of_run(clients, resume, building)
            with step_progress(building.site.timezone) as progress:
                driver = RunDriver(clients, building, settings.data_dir, options=options,
                                   progress=progress, retry_timeout_s=live.service_wait_s,
                                   allow_degraded=allow_degraded)
                t0 = time.monotonic()
                result = driver.run(spec)
            console.print(f"run {result.run_id}: {result.status.value}, last step "
                          f"{result.last_step}, {time.monotonic() - t0:.1f} s")
            from services.orchestrator.study.datastore_io import degraded_steps

            print_degraded(degraded_steps(clients.datastore, [result.run_id]))
        except KeyboardInterrupt:
            err_console.print("interrupted: continue with `ems run --resume RUN`")
            raise typer.Exit(130) from None
        except EmsError as exc:
            error_line(exc.detail)
            raise typer.Exit(EXIT_USAGE) from None
        finally:
            clients.close()


def _spec_of_run(clients: StackClients, run_id: str,
                 building: Building) -> tuple[RunSpec, RunOptions]:
    """The spec and options a run was created with, from its datastore record (its times are
    read back in the building's time zone: the record holds only their UTC offsets)."""
    from services.orchestrator.run.runner import RunOptions
    from services.orchestrator.run.scenarios import Period, RunSpec

    run = clients.datastore.get_run(run_id)
    cfg = run.config
    tz = ZoneInfo(building.site.timezone)
    period = Period(datetime.fromisoformat(cfg["start_local"]).astimezone(tz),
                    datetime.fromisoformat(cfg["end_local"]).astimezone(tz),
                    float(cfg["warmup_days"]), building.ocp.ts_s)
    spec = RunSpec(run.scenario, run.year, period, run.dataset)
    options = RunOptions(seed=int(cfg["seed"]), sensor_noise_sigma_k=cfg.get("sensor_noise_sigma_k"),
                         tag=str(cfg["tag"]))
    if options.run_id(spec) != run_id:
        raise typer.BadParameter(f"run {run_id} was not made by `ems run`/`ems study`")
    return spec, options


def study(
    quick: Annotated[bool, typer.Option(help="a few weeks across a month boundary")] = False,
    workers: Annotated[int, typer.Option(
        min=1, max=16, help="runs in parallel (a run's steps are sequential and keep about one "
                            "core busy; 5 kept two cores busy here)")] = 5,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX,
                                      help="seed of the data set, noise and training")] = 42,
    seeds: Annotated[str | None, typer.Option(
        help="repeat the study over these seeds (comma-separated, e.g. 42,43,44; replaces "
             "--seed): one report per seed and one with the mean, 95 % confidence interval "
             "and paired scenario differences over the seeds")] = None,
    option: DatasetOptionFlags = None,
    out: Annotated[Path | None, typer.Option(
        help="report directory (default: reports/study[-quick][.<data-set options>]"
             "[.seeds<a>-<b>…])")] = None,
    oracle: Annotated[bool, typer.Option(
        help="add SO and SOc (ε̃ from the twin's residual oracle; SOc comfort only) for each "
             "evaluation year: the report then splits the tracking error by its causes")] = False,
    model: Annotated[ModelChoice, typer.Option(
        "--model", help="identified: also S0i and S1i for each evaluation year, whose "
                        "controller model is identified from the S0 run of the year before "
                        "(the twin is unchanged); the report adds 'Identified model'")
    ] = ModelChoice.nominal,
    executor: Annotated[Executor, typer.Option(
        help="local: the runs in threads against one stack on this machine; ray: each run a "
             "Ray task with its own stack on its node, all writing to EMS_DATABASE_URL (a "
             "PostgreSQL URL every node reaches); a run whose node dies is retried elsewhere "
             "from its last snapshot")] = Executor.local,
    address: Annotated[str | None, typer.Option(
        help="(ray) the cluster: auto (a running one), ray://HOST:10001 (Ray Client), or "
             "none: a Ray started on this machine for the study")] = None,
    node_dir: Annotated[Path | None, typer.Option(
        help="(ray) where each node keeps the data sets and run directories "
             "(default: <tmp>/resems-ray)")] = None,
    allow_degraded: AllowDegraded = False,
    data_dir: DataDir = None,
) -> None:
    """The study of DESIGN §6: S0 for 2021–2023, S1–S5 for 2022 and 2023, then the report."""
    from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
    from services.orchestrator.run.scenarios import study_runs
    from services.orchestrator.study.study import run_all, write_report, write_seed_reports

    settings = _settings(data_dir)
    if out is not None:
        data_dir_checked(out, "--out")
    building = building_checked(settings.building_file)
    seed_list = parse_seeds(seeds) if seeds is not None else [seed]
    datasets = {s: dataset_of(s, option, building) for s in seed_list}
    dataset = datasets[seed_list[0]]
    identified = model is ModelChoice.identified
    tag = "quick" if quick else "full"
    specs = [spec for s in seed_list
             for spec in study_runs(building, quick=quick, dataset=datasets[s], oracle=oracle,
                                    identified=identified)]
    seed_of = {datasets[s]: s for s in seed_list}
    check_run_ids([RunOptions(seed=seed_of[spec.dataset], tag=tag).run_id(spec)
                   for spec in specs])
    out_dir = out or settings.data_dir / "reports" / (
        study_dir_name(quick, dataset, oracle, identified)
        + (f".seeds{'-'.join(str(s) for s in seed_list)}" if seeds is not None else ""))

    def options_of(spec: RunSpec) -> RunOptions:
        return RunOptions(seed=seed_of[spec.dataset], tag=tag)

    on_ray = executor is Executor.ray
    if on_ray:
        from services.orchestrator.study.ray_executor import check_shared_database, ray_module
        try:
            ray_module()
            database_url = check_shared_database(settings.database_url)
        except EmsError as exc:
            raise typer.BadParameter(exc.detail, param_hint="--executor") from None
    with (shared_datastore(settings) if on_ray else connected(settings)) as live:
        made: list[StackClients] = []
        try:
            if on_ray:
                from services.orchestrator.study.ray_executor import TaskConfig, run_all_ray

                cfg = TaskConfig(database_url=database_url,
                                 building_file=str(settings.building_file.resolve())
                                 if settings.building_file else None,
                                 node_dir=str(node_dir) if node_dir else None,
                                 retry_timeout_s=settings.service_wait_s,
                                 allow_degraded=allow_degraded)
                outcome = run_all_ray(specs, options_of, cfg, address=address,
                                      progress=console.print)
            else:
                with step_progress(building.site.timezone) as progress:
                    def make_driver(stop: threading.Event, spec: RunSpec) -> RunDriver:
                        clients = StackClients.from_settings(live)
                        made.append(clients)
                        return RunDriver(clients, building, settings.data_dir,
                                         options=options_of(spec), progress=progress,
                                         stop=stop, retry_timeout_s=live.service_wait_s,
                                         allow_degraded=allow_degraded)

                    outcome = run_all(specs, make_driver, workers=workers)
            notes = study_notes(outcome, workers, on_ray=on_ray)
            reader = StackClients.from_settings(live)
            made.append(reader)
            title = ("resEMS study" + (" (quick)" if quick else "")
                     + (f", data set {dataset}" if "." in dataset else "")
                     + (", with the oracle scenarios SO and SOc" if oracle else "")
                     + (", with the identified-model scenarios S0i and S1i"
                        if identified else ""))
            if seeds is not None:
                report_md = write_seed_reports(outcome, reader.datastore, building, out_dir,
                                               datasets=datasets, title=title, notes=notes)
            else:
                report_md = write_report(outcome, reader.datastore, building, out_dir,
                                         title=title, notes=notes).report_md
            from services.orchestrator.study.datastore_io import degraded_steps

            degraded = degraded_steps(reader.datastore,
                                      [r.run_id for r in outcome.runs.values()])
        except KeyboardInterrupt:
            err_console.print("interrupted: run `ems study` again to continue where it stopped")
            raise typer.Exit(130) from None
        except EmsError as exc:
            error_line(exc.detail)
            raise typer.Exit(EXIT_USAGE) from None
        finally:
            for c in made:
                c.close()
    if seeds is None:
        console.print((out_dir / "summary.md").read_text())
    print_degraded(degraded)
    console.print(f"report: {report_md}  ({outcome.wall_time_s:.0f} s)")
    (out_dir / "wall_time.json").write_text(json.dumps(
        {"wall_time_s": outcome.wall_time_s, "executor": executor.value, "workers": workers,
         "runs": outcome.run_wall_time_s, "steps": outcome.run_steps}, indent=2))


def parse_seeds(text: str) -> list[int]:
    """``42,43,44`` → [42, 43, 44]: distinct non-negative integers, in the order given."""
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise typer.BadParameter(f"{text!r}: give seeds as integers separated by commas, "
                                 "e.g. 42,43,44", param_hint="--seeds") from None
    if not seeds:
        raise typer.BadParameter("give at least one seed", param_hint="--seeds")
    if len(set(seeds)) != len(seeds):
        raise typer.BadParameter(f"{text!r} names a seed twice", param_hint="--seeds")
    if any(s < 0 or s > 2**32 - 1 for s in seeds):
        raise typer.BadParameter("seeds are integers from 0 to 2³² − 1", param_hint="--seeds")
    return seeds


def study_dir_name(quick: bool, dataset: str, oracle: bool = False,
                   identified: bool = False) -> str:
    """``study`` / ``study-quick``, with the data set's option tokens when it has options
    (``study-quick.lg3``), ``oracle`` with the oracle scenarios (``study-quick.oracle``) and
    ``identified`` with S0i/S1i (``study-quick.identified``), so none overwrites the plain
    report."""
    tokens = dataset.split(".")[1:]
    return ".".join(["study-quick" if quick else "study", *tokens,
                     *(["oracle"] if oracle else []), *(["identified"] if identified else [])])


def study_notes(outcome: StudyOutcome, workers: int, *, on_ray: bool = False) -> list[str]:
    """The report's lines on how long the study took: in all, per run, runs reused."""
    steps = sum(outcome.run_steps.values())
    rate = steps / outcome.wall_time_s if outcome.wall_time_s > 0 else 0.0
    how = "as Ray tasks" if on_ray else f"with {workers} workers"
    notes = [f"wall time of the runs: {outcome.wall_time_s:.0f} s {how}, "
             f"{steps} steps driven ({rate:.1f} steps/s)"]
    for run_id, seconds in outcome.run_wall_time_s.items():
        n = outcome.run_steps.get(run_id, 0)
        notes.append(f"{run_id}: {seconds:.0f} s, {n} steps" if n
                     else f"{run_id}: finished before, reused")
    return notes


def compare(
    run_a: Annotated[str, typer.Argument(help="first run id")],
    run_b: Annotated[str | None, typer.Argument(
        help="second run id (default: the same id, in --data-dir-b)")] = None,
    data_dir: DataDir = None,
    data_dir_b: Annotated[Path | None, typer.Option(
        help="data directory of the second run (default: --data-dir)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the comparison as JSON")] = False,
) -> None:
    """Compare two runs step by step, bit for bit (solver timings excluded): the first step and
    field where they differ and the largest difference of every field. Exit code 0 if the runs
    are identical, 1 if they differ."""
    from rich.table import Table

    from services.orchestrator.study.compare import compare_stored_runs

    if run_b is None and data_dir_b is None:
        raise typer.BadParameter("give a second run id or --data-dir-b")
    settings_a = _settings(data_dir, write=False)
    settings_b = (_settings(data_dir_b, write=False, hint="--data-dir-b")
                  if data_dir_b is not None else settings_a)
    try:
        result = compare_stored_runs(run_a, run_b or run_a, settings_a, settings_b)
    except EmsError as exc:
        error_line(exc.detail)
        raise typer.Exit(EXIT_USAGE) from None
    if as_json:
        typer.echo(json.dumps(result.to_json(), indent=2, default=str))
        raise typer.Exit(0 if result.identical else 1)
    console.print(f"{result.common_steps} common steps, {result.identical_steps} identical; "
                  f"{len(result.only_in_a)} only in A, {len(result.only_in_b)} only in B")
    if result.identical:
        console.print("[green]identical[/green], bit for bit")
        raise typer.Exit(0)
    console.print(f"first differing step {result.first_step}: "
                  + ", ".join(result.first_leaves))
    table = Table("field", "steps differing", "first step", "max |Δ|", "at step", "where")
    for f in sorted(result.fields.values(), key=lambda f: (f.first_step or 0, f.name)):
        table.add_row(f.name, str(f.steps_differing), str(f.first_step), f"{f.max_abs:.3g}",
                      str(f.max_abs_step), f.max_abs_leaf or "")
    console.print(table)
    raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("run")(run)
    app.command("study")(study)
    app.command("compare")(compare)
