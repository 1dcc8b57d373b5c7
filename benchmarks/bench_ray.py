"""What the Ray executor costs (issue 15): scheduling overhead per run, and a study's wall time
with the local executor against Ray on the same machine. Prints JSON.

* ``noop_task_ms``: round trip of an empty Ray task (submit → result), median and p95 over
  ``--noop`` tasks on a local Ray;
* per run on Ray: the seconds its task took to bring up the run's own stack on its node
  (``startup_s``) — the executor's real overhead per run, which the local executor pays once
  per study;
* ``--study``: the same short study (S0 2022, S2 2023 for each ``--seeds`` seed, ``--days``
  days after one warm-up day) with both executors, wall time and steps/s of each; ``--quick``
  instead runs ``ems study --quick`` both ways (13 runs a seed, several minutes each).

PostgreSQL is the shared datastore (``--database-url``, default a fresh database on
127.0.0.1:5432, dropped afterwards). Needs ``pip install -e ".[ray]"``.

    python benchmarks/bench_ray.py --noop 200 --study --seeds 42 --days 2
    python benchmarks/bench_ray.py --quick --seeds 42,43
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import psycopg
import ray

from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import RunSpec, quick_period
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    ServiceSpec,
    free_ports,
    start_services,
    stop_services,
)
from services.orchestrator.study.ray_executor import TaskConfig, run_all_ray
from services.orchestrator.study.study import run_all
from shared.building import load_building

PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/test"
LOOPBACK_RAY_ENV = {"RAY_AUTH_MODE": "disabled"}
"""A cluster of this machine's loopback only: without Ray's token authentication, which
``ray start`` and a client in another process would otherwise have to share."""


def _noop() -> int:
    return 1


def noop_overhead(n: int) -> dict[str, float]:
    task = ray.remote(num_cpus=1)(_noop)
    ray.get(task.remote())   # a worker up before timing
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        ray.get(task.remote())
        times.append((time.perf_counter() - t0) * 1000)
    times.sort()
    return {"median": statistics.median(times), "p95": times[int(0.95 * (len(times) - 1))]}


def _specs(seeds: list[int], days: int) -> list[RunSpec]:
    b = load_building()
    out = []
    for seed in seeds:
        ds = f"synthetic-seed{seed}"
        p22 = quick_period(2022, b, start_day=30, days=days, warmup_days=1)
        p23 = quick_period(2023, b, start_day=30, days=days, warmup_days=1)
        out += [RunSpec("S0", 2022, p22, ds), RunSpec("S2", 2023, p23, ds, needs=(("S0", 2022),))]
    return out


def _options(spec: RunSpec) -> RunOptions:
    return RunOptions(seed=int(spec.dataset.removeprefix("synthetic-seed")), tag="bench")


def short_study(seeds: list[int], days: int, database_url: str, work: Path) -> dict[str, Any]:
    specs = _specs(seeds, days)
    steps = sum(s.period.n_steps for s in specs)
    # the shared database's schema first, by a datastore of this process
    settings = OrchestratorSettings(data_dir=work / "driver", database_url=database_url)
    settings.data_dir.mkdir(parents=True)
    reader = start_services(settings, specs=[ServiceSpec.default("datastore", free_ports(1)[0])],
                            write_state=False)
    lines: list[str] = []
    try:
        t0 = time.monotonic()
        run_all_ray(specs, _options, TaskConfig(database_url=database_url,
                                                node_dir=str(work / "nodes")),
                    progress=lines.append)
        ray_wall = time.monotonic() - t0
    finally:
        stop_services(reader)
    startups = [float(line.split("(")[1].split(" s to start")[0]) for line in lines]
    local_dir = work / "local"
    local_dir.mkdir()
    local = OrchestratorSettings(data_dir=local_dir)
    handles = start_services(local, specs=[ServiceSpec.default(n, p) for n, p in zip(
        ("datastore", "estimator", "twin", "controller"), free_ports(4), strict=True)],
        write_state=False)
    try:
        t0 = time.monotonic()
        live = local.model_copy(update={"api_token": handles.api_token,
                                        **handles.client_urls().model_dump()})
        made: list[StackClients] = []

        def make(stop: threading.Event, spec: RunSpec) -> RunDriver:
            made.append(StackClients.from_settings(live))
            return RunDriver(made[-1], load_building(), local_dir, options=_options(spec),
                             stop=stop)

        run_all(specs, make, workers=2)
        local_wall = time.monotonic() - t0
        for c in made:
            c.close()
    finally:
        stop_services(handles)
    return {"runs": len(specs), "steps": steps,
            "ray": {"wall_s": ray_wall, "steps_per_s": steps / ray_wall,
                    "stack_startup_s": {"median": statistics.median(startups),
                                        "max": max(startups), "per_run": startups}},
            "local": {"wall_s": local_wall, "steps_per_s": steps / local_wall,
                      "note": "one stack started before timing, 2 workers"}}


def quick_study(seeds: str, database_url: str, work: Path, address: str,
                executors: tuple[str, ...] = ("local", "ray")) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for executor in executors:
        data_dir = work / executor
        env = {**os.environ, "EMS_PORT_OFFSET": "700", **LOOPBACK_RAY_ENV}
        cmd = [sys.executable, "-m", "services.cli", "study", "--quick", "--seeds", seeds,
               "--data-dir", str(data_dir)]
        if executor == "ray":
            env["EMS_DATABASE_URL"] = database_url
            cmd += ["--executor", "ray", "--address", address, "--node-dir", str(work / "nodes")]
        t0 = time.monotonic()
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
        wall = json.loads(next((data_dir / "reports").glob("*/wall_time.json")).read_text())
        out[executor] = {"command_s": time.monotonic() - t0, "runs_wall_s": wall["wall_time_s"],
                         "steps": sum(wall["steps"].values())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--noop", type=int, default=200)
    ap.add_argument("--study", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seeds", default="42")
    ap.add_argument("--days", type=int, default=2)
    ap.add_argument("--database-url", default=None)
    ap.add_argument("--executors", default="local,ray", help="(--quick) which to time")
    ap.add_argument("--ray-cpus", type=int, default=5,
                    help="(--quick) logical CPUs of the Ray head: runs at once, like the local "
                         "executor's 5 workers")
    ap.add_argument("--work-dir", type=Path, default=None,
                    help="keep the data directories (and the reports) here")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    name = None
    url = args.database_url
    if url is None:
        name = f"resems_bench_{uuid.uuid4().hex[:8]}"
        with psycopg.connect(PG_ADMIN, autocommit=True) as admin:
            admin.execute(f'CREATE DATABASE "{name}"')
        url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    result: dict[str, Any] = {"cpus": os.cpu_count(), "ray": ray.__version__}
    try:
        with tempfile.TemporaryDirectory() as tmp_dir:
            tmp = str(args.work_dir) if args.work_dir else tmp_dir
            if args.quick:
                ray_cli = str(Path(sys.executable).parent / "ray")
                head = subprocess.run([ray_cli, "start", "--head", "--port", "6390",
                                       "--num-cpus", str(args.ray_cpus),
                                       "--include-dashboard", "false"],
                                      check=False, capture_output=True,
                                      env={**os.environ, **LOOPBACK_RAY_ENV})
                if head.returncode:
                    raise SystemExit(f"ray start failed: {head.stderr.decode()[-2000:]}")
                try:
                    result["quick"] = quick_study(args.seeds, url, Path(tmp), "127.0.0.1:6390",
                                                  tuple(args.executors.split(",")))
                finally:
                    subprocess.run([ray_cli, "stop", "--force"], capture_output=True,
                                   env={**os.environ, **LOOPBACK_RAY_ENV})
            else:
                ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
                try:
                    result["noop_task_ms"] = noop_overhead(args.noop)
                    if args.study:
                        result["short_study"] = short_study(seeds, args.days, url, Path(tmp))
                finally:
                    ray.shutdown()
    finally:
        if name is not None:
            with psycopg.connect(PG_ADMIN, autocommit=True) as admin:
                admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
