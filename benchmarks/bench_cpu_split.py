"""Where a running study's CPU time goes (issue 7, DESIGN §10): CPU milliseconds per SiL step.

Attaches to the stack in ``<data-dir>/ems-up.json`` while ``ems study`` or ``ems run`` drives
it, samples the CPU time (user + system) of every service process and its children (uvicorn
workers) and of the orchestrator over ``--seconds``, counts the steps the datastore recorded in
that window, and prints JSON: steps per second, CPU ms per step per process, their sum and the
throughput that sum allows on this machine's cores.

    python benchmarks/bench_cpu_split.py --data-dir /path/to/var --seconds 60
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path
from typing import Any

import psutil

from services.orchestrator.stack.processes import ServiceHandles, load_handles
from shared.clients.datastore import DatastoreClient
from shared.schemas.datastore import RunStatus


def _tree(proc: psutil.Process) -> list[psutil.Process]:
    try:
        return [proc, *proc.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _cpu_s(procs: list[psutil.Process]) -> float:
    total = 0.0
    for p in procs:
        with contextlib.suppress(psutil.NoSuchProcess):   # a worker that ended mid-window
            t = p.cpu_times()
            total += t.user + t.system
    return total


def _groups(handles: ServiceHandles, orchestrator_pid: int | None) -> dict[str, list[psutil.Process]]:
    groups: dict[str, list[psutil.Process]] = {}
    parents: set[int] = set()
    for name, svc in handles.services.items():
        proc = svc.process()
        if proc is None:
            raise SystemExit(f"service {name} (pid {svc.pid}) is not running")
        groups[name] = _tree(proc)
        parents.add(proc.ppid())
    if handles.supervisor is not None and handles.supervisor.alive():
        # the services' parent is the stack's supervisor; a stack `ems study` / `ems run`
        # started itself has that command as the supervisor's parent
        sup = psutil.Process(handles.supervisor.pid)
        groups["supervisor"] = [sup]
        parents = {sup.ppid()}
    if orchestrator_pid is None:
        # `ems study` / `ems run` that started the stack itself
        candidates = [pid for pid in parents if pid > 1]
        orchestrator_pid = candidates[0] if len(candidates) == 1 else None
    if orchestrator_pid is not None:
        groups["orchestrator"] = [psutil.Process(orchestrator_pid)]
    return groups


def _steps(client: DatastoreClient) -> int:
    running = client.list_runs(status=RunStatus.running)
    return sum(client.run_status(r.run_id).n_steps for r in running)


def measure(data_dir: Path, seconds: float, orchestrator_pid: int | None) -> dict[str, Any]:
    handles = load_handles(data_dir)
    if handles is None:
        raise SystemExit(f"no running stack in {data_dir} (ems-up.json)")
    groups = _groups(handles, orchestrator_pid)
    with DatastoreClient(handles.url("datastore"), token=handles.api_token) as client:
        cpu0 = {n: _cpu_s(ps) for n, ps in groups.items()}
        steps0, t0 = _steps(client), time.monotonic()
        time.sleep(seconds)
        cpu1 = {n: _cpu_s(ps) for n, ps in groups.items()}
        steps1, t1 = _steps(client), time.monotonic()
    steps = steps1 - steps0
    if steps <= 0:
        raise SystemExit("no step was recorded in the window (a run finished or none runs)")
    per_step = {n: 1000 * (cpu1[n] - cpu0[n]) / steps for n in groups}
    total = sum(per_step.values())
    cores = psutil.cpu_count() or 1
    return {
        "window_s": round(t1 - t0, 1), "steps": steps,
        "steps_per_s": round(steps / (t1 - t0), 1),
        "cpu_ms_per_step": {n: round(v, 2) for n, v in per_step.items()},
        "cpu_ms_per_step_total": round(total, 2),
        "cores": cores,
        "steps_per_s_the_cores_allow": round(1000 * cores / total, 1),
        "load_average_1min": round(psutil.getloadavg()[0], 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", type=Path, default=Path("var"))
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--orchestrator-pid", type=int, default=None,
                    help="the ems study/run process, when it did not start the stack itself")
    args = ap.parse_args()
    print(json.dumps(measure(args.data_dir, args.seconds, args.orchestrator_pid), indent=2))


if __name__ == "__main__":
    main()
