"""The study (DESIGN §6): runs in dependency order, in parallel up to a worker count, then the
report. Finished runs are reused; interrupted ones resume.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from services.orchestrator.run.runner import RunDriver, RunOptions
from services.orchestrator.run.scenarios import RunSpec
from services.orchestrator.study.datastore_io import read_study_inputs
from services.orchestrator.study.report import StudyReport, write_study_report
from shared.building import Building
from shared.clients.datastore import DatastoreClient
from shared.schemas.datastore import Run, RunStatus

log = logging.getLogger("resems.orchestrator")


@dataclass
class StudyOutcome:
    runs: dict[tuple[str, str, int], Run]   # by RunSpec.uid: (data set, scenario, year)
    wall_time_s: float
    run_wall_time_s: dict[str, float]
    run_steps: dict[str, int]   # steps driven by this study per run; 0: finished before, reused
    report: StudyReport | None = None


@dataclass(frozen=True)
class _Driven:
    run: Run
    seconds: float
    steps: int


def run_all(
    specs: Sequence[RunSpec],
    make_driver: Callable[[threading.Event, RunSpec], RunDriver],
    *,
    workers: int = 2,
) -> StudyOutcome:
    """Run every spec once its ``needs`` have finished; at most ``workers`` at a time.

    ``make_driver(stop, spec)`` builds the driver of ``spec``'s run (its options, e.g. the
    seed, may depend on the run); it returns (resumably) once ``stop`` is set; an
    interrupt (Ctrl-C, SIGTERM) sets it, waits for the runs to reach their snapshot, and
    re-raises.
    """
    stop = threading.Event()
    t0 = time.monotonic()
    done: dict[tuple[str, str, int], Run] = {}
    driven: dict[str, _Driven] = {}
    pending = list(specs)
    running: dict[Future[_Driven], RunSpec] = {}

    def job(spec: RunSpec) -> _Driven:
        start = time.monotonic()
        driver = make_driver(stop, spec)
        run = driver.run(spec)
        return _Driven(run, time.monotonic() - start, driver.steps_run)

    with ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="run") as pool:
        try:
            _schedule(pending, running, done, driven, pool, job, workers)
        except BaseException:
            stop.set()
            raise
    return StudyOutcome(runs=done, wall_time_s=time.monotonic() - t0,
                        run_wall_time_s={r: d.seconds for r, d in driven.items()},
                        run_steps={r: d.steps for r, d in driven.items()})


def _schedule(pending: list[RunSpec], running: dict[Future[_Driven], RunSpec],
              done: dict[tuple[str, str, int], Run], driven: dict[str, _Driven],
              pool: ThreadPoolExecutor, job: Callable[[RunSpec], _Driven],
              workers: int) -> None:
    """Submit runs as their needs finish, until every one has finished."""
    while pending or running:
        ready = [s for s in pending if all(n in done for n in s.need_uids)]
        for spec in ready[: max(0, workers - len(running))]:
            pending.remove(spec)
            running[pool.submit(job, spec)] = spec
        if not running:
            stuck = ", ".join(f"{s.scenario} {s.year}" for s in pending)
            raise RuntimeError(f"runs wait for runs that cannot finish: {stuck}")
        finished, _ = wait(running, return_when=FIRST_COMPLETED)
        for fut in finished:
            spec = running.pop(fut)
            result = fut.result()   # a failed run stops the study with its error
            run = result.run
            if run.status is not RunStatus.finished:
                raise RuntimeError(f"run {run.run_id} stopped at step {run.last_step}")
            done[spec.uid] = run
            driven[run.run_id] = result


def write_report(
    outcome: StudyOutcome,
    datastore: DatastoreClient,
    building: Building,
    out_dir: Path,
    *,
    title: str,
    notes: Sequence[str] = (),
) -> StudyReport:
    """The study report from the datastore's records of the study's runs."""
    run_ids = [r.run_id for r in outcome.runs.values()]
    runs, frames = read_study_inputs(datastore, run_ids, building, delivered=True)
    return write_study_report(runs, frames, out_dir, building, title=title, notes=notes)


def quick_options(seed: int = 42) -> RunOptions:
    return RunOptions(seed=seed, tag="quick")


def write_seed_reports(
    outcome: StudyOutcome,
    datastore: DatastoreClient,
    building: Building,
    out_dir: Path,
    *,
    datasets: Mapping[int, str],
    title: str,
    notes: Sequence[str] = (),
) -> Path:
    """A study over several seeds: each seed's own report in ``out_dir/seed-<seed>/``, and
    in ``out_dir`` the means, confidence intervals and paired differences over the seeds
    (:mod:`services.orchestrator.study.seeds`). ``datasets[seed]`` is that seed's data set."""
    from services.orchestrator.study.seeds import seed_tables, study_day_sums, write_seeds_report

    sums, reports = {}, {}
    for seed, dataset in sorted(datasets.items()):
        run_ids = [run.run_id for uid, run in outcome.runs.items() if uid[0] == dataset]
        runs, frames = read_study_inputs(datastore, run_ids, building, delivered=True)
        report = write_study_report(runs, frames, out_dir / f"seed-{seed}", building,
                                    title=f"{title}, seed {seed}")
        reports[seed] = report.out_dir
        sums[seed] = study_day_sums(runs, frames, building)
        del frames
    return write_seeds_report(seed_tables(sums, building), out_dir, title=title,
                              seeds=sorted(datasets), seed_reports=reports, notes=notes)
