"""SiL benchmark (issues 7 and 13, DESIGN §10): one run over REST with every service a process.

Prints JSON: step latency (median, p95) split by the calls the orchestrator makes, the run's
wall time, the CPU time (user + system) per step of every process (each service with its
workers, and this orchestrator), each service's memory (RSS) at the start and the end, and
extrapolations to a full year and to the full study (13 year-long runs, ``--workers`` in
parallel). ``--count-requests`` runs the services with access logs and counts the HTTP
requests each one served per step, by method and route (the logs cost a little CPU, so the
CPU figures of such a run are slightly high).

    python benchmarks/bench_sil.py --days 30          # the issue's 30-day run
    python benchmarks/bench_sil.py --days 3 --warmup-days 1 --count-requests

CPU and memory per step are counted from step ``--steady-from`` (48: the first day) to the
run's end, so that creating the run (the twin loading its data set, the datastore its run)
does not weigh on a short run's per-step figures; ``cpu_ms_per_step_with_setup`` keeps the
figure over the whole run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import statistics
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import psutil

from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import start_services, stop_services
from shared.boundary.store import dataset_name, load_year
from shared.building import load_building

STEPS_PER_YEAR = 365 * 48 + 7 * 48
STUDY_RUNS = 13


def _timed(store: dict[str, list[float]], name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            store[name].append(time.perf_counter() - t)

    return wrapper


def _rss_mb(handles: Any) -> dict[str, float]:
    out = {}
    for name, proc in handles.services.items():
        p = proc.process()
        if p is None:
            out[name] = float("nan")
            continue
        procs = [p, *p.children(recursive=True)]
        out[name] = round(sum(q.memory_info().rss for q in procs) / 2**20, 1)
    return out


def _cpu_s(handles: Any, *, system_only: bool = False) -> dict[str, float]:
    """CPU seconds (user + system, or system only) of every service's process tree and of
    this process."""
    def seconds(t: Any) -> float:
        return float(t.system if system_only else t.user + t.system)

    out = {}
    for name, proc in handles.services.items():
        p = proc.process()
        total = 0.0
        for q in [] if p is None else [p, *p.children(recursive=True)]:
            with contextlib.suppress(psutil.NoSuchProcess):
                total += seconds(q.cpu_times())
        out[name] = total
    out["orchestrator"] = seconds(psutil.Process().cpu_times())
    return out


_ACCESS = re.compile(r'"(GET|POST|PUT|PATCH|DELETE) ([^ ?"]+)[^"]*" (\d{3})')


def _requests(log_dir: Path) -> dict[str, dict[str, int]]:
    """Requests per service, by ``METHOD route`` (ids replaced by ``{}``), from access logs."""
    out: dict[str, dict[str, int]] = {}
    for log in sorted(log_dir.glob("*.log")):
        counts: dict[str, int] = defaultdict(int)
        for line in log.read_text(errors="replace").splitlines():
            if (m := _ACCESS.search(line)) is None:
                continue
            route = "/".join("{}" if part.isdigit() or (len(part) > 3 and any(
                c.isdigit() for c in part)) else part
                             for part in m.group(2).split("/"))
            counts[f"{m.group(1)} {route}"] += 1
        if counts:
            out[log.stem] = dict(sorted(counts.items()))
    return out


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values) * 1000
    return {"median_ms": round(float(np.median(a)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2),
            "mean_ms": round(float(a.mean()), 2), "n": int(a.size)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--days", type=int, default=30)
    ap.add_argument("--warmup-days", type=float, default=7.0)
    ap.add_argument("--scenario", default="S0")
    ap.add_argument("--year", type=int, default=2023)
    ap.add_argument("--workers", type=int, default=2, help="for the study extrapolation")
    ap.add_argument("--data-dir", type=Path, default=None)
    ap.add_argument("--steady-from", type=int, default=48,
                    help="count CPU and memory per step from this step on (run set-up excluded)")
    ap.add_argument("--count-requests", action="store_true",
                    help="access logs on: count the requests per service and route per step")
    args = ap.parse_args()

    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="bench-sil-"))
    building = load_building()
    name = dataset_name(42)
    for y in (args.year - 1, args.year, args.year + 1):   # build outside the timed loop
        load_year(name, y, data_dir, building=building)
    settings = OrchestratorSettings(data_dir=data_dir, access_log=args.count_requests)
    tz = ZoneInfo(building.site.timezone)
    start = datetime(args.year, 1, 1, tzinfo=tz)
    period = Period(start, start + timedelta(days=args.days), args.warmup_days,
                    building.ocp.ts_s)
    t_up = time.perf_counter()
    handles = start_services(settings)
    up_s = time.perf_counter() - t_up
    try:
        live = settings.model_copy(update={"api_token": handles.api_token,
                                           **handles.client_urls().model_dump()})
        clients = StackClients.from_settings(live)
        calls: dict[str, list[float]] = defaultdict(list)
        clients.controller.cycle = _timed(calls, "controller_cycle", clients.controller.cycle)
        clients.twin.advance = _timed(calls, "twin_advance", clients.twin.advance)
        clients.twin.snapshot = _timed(calls, "twin_snapshot", clients.twin.snapshot)
        clients.estimator.train = _timed(calls, "estimator_train", clients.estimator.train)
        step_times: list[float] = []
        last = [time.perf_counter()]

        steady: dict[str, Any] = {}

        def progress(_p: Any) -> None:
            now = time.perf_counter()
            step_times.append(now - last[0])
            last[0] = now
            if len(step_times) == args.steady_from:
                steady.update(cpu=_cpu_s(handles), sys=_cpu_s(handles, system_only=True),
                              mem=_rss_mb(handles), steps=len(step_times))

        mem_start = _rss_mb(handles)
        cpu_start = _cpu_s(handles)
        driver = RunDriver(clients, building, data_dir, options=RunOptions(tag="bench"),
                           progress=progress)
        t0 = time.perf_counter()
        last[0] = t0
        run = driver.run(RunSpec(args.scenario, args.year, period, name))
        wall = time.perf_counter() - t0
        cpu_end = _cpu_s(handles)
        sys_end = _cpu_s(handles, system_only=True)
        mem_end = _rss_mb(handles)
        solve = clients.datastore.read_columns(run.run_id, ["solve_time_s"])["solve_time_s"]
        clients.close()
    finally:
        stop_services(handles)

    n = len(step_times)
    per_step = statistics.fmean(step_times)
    cpu_with_setup = {k: round(1000 * (cpu_end[k] - cpu_start[k]) / n, 2) for k in cpu_start}
    if not steady:
        raise SystemExit(f"the run has {n} steps, fewer than --steady-from {args.steady_from}")
    n_steady = n - steady["steps"]
    cpu_ms = {k: round(1000 * (cpu_end[k] - steady["cpu"][k]) / n_steady, 2) for k in cpu_start}
    cpu_total = sum(cpu_ms.values())
    sys_ms = {k: round(1000 * (sys_end[k] - steady["sys"][k]) / n_steady, 2) for k in cpu_start}
    requests = _requests(data_dir / "logs") if args.count_requests else None
    out = {
        "run_id": run.run_id,
        "steps": n,
        "services_up_s": round(up_s, 1),
        "wall_time_s": round(wall, 1),
        "step": _stats(step_times),
        "by_call": {k: _stats(v) for k, v in calls.items()},
        "controller_solver": _stats([s for s in solve if s is not None]),
        "cpu_ms_per_step": cpu_ms,
        "cpu_ms_per_step_total": round(cpu_total, 2),
        "cpu_ms_per_step_of_which_system": sys_ms,
        "cpu_counted_from_step": steady["steps"],
        "cpu_ms_per_step_with_setup": cpu_with_setup,
        "steps_per_s_the_cores_allow": round(1000 * (psutil.cpu_count() or 1) / cpu_total, 1),
        "requests_per_step": None if requests is None else {
            svc: {"total": round(sum(c.values()) / n, 2),
                  **{r: round(v / n, 3) for r, v in c.items()}}
            for svc, c in requests.items()},
        "memory_rss_mb": {"start": mem_start, "steady_from": steady["mem"], "end": mem_end},
        "cpu_count": psutil.cpu_count(),
        "extrapolated": {
            "year_run_min": round(per_step * STEPS_PER_YEAR / 60, 1),
            "study_min": round(per_step * STEPS_PER_YEAR * STUDY_RUNS / 60 / args.workers, 1),
            "study_assumes": f"{args.workers} runs in parallel scale perfectly (an upper bound "
                             "on speed; the services are shared)",
        },
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
