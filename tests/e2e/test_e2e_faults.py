"""Faults under supervision (issue 11): every service's master killed mid-run, and a fuzzer.

One stack of the real services on free ports, supervised as under `ems up`, the controller
with two uvicorn workers. Short runs: half a day of warm-up, then 31 January .. 2 February
2023, so S1 trains on its own data at 1 February (step 72 of 120) and predicts with the
estimator after it.

1. ``kill -9`` of each service's master, one after the other, while a run goes on: the
   supervisor restarts each, the runner waits for it and resumes from the twin's snapshot; the
   run ends with every step recorded once and the zone temperatures of the same run without
   faults (1e-6 K). The estimator is killed before the training, while the run does not need
   it: after the training a missing estimator is, by design, a degraded step (ε̃ = 0), not a
   fault to hide.
2. A seeded junk-request loop (random methods, ids, query values and bodies, with the token)
   against every endpoint of the four services while two runs of S1 (under two run ids) go
   on: both equal the solo run bit for bit, no request got a server error, no service died. schemathesis is not in this branch's test extra
   (the fuzzing item of issue 11 adds it); this loop stands in for it here.
"""

from __future__ import annotations

import json
import os
import random
import signal
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any
from zoneinfo import ZoneInfo

import httpx
import numpy as np
import pytest

from services.orchestrator.run.runner import RunDriver, RunOptions, StepProgress
from services.orchestrator.run.scenarios import Period, RunSpec
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    SERVICE_ORDER,
    ServiceHandles,
)
from services.orchestrator.study.records import compare_runs
from shared.building import load_building
from shared.schemas.datastore import StepRecord

from e2e_stack import stack_clients, stack_on_free_ports  # isort: skip

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(600)]

BUILDING = load_building()
TZ = ZoneInfo(BUILDING.site.timezone)
DATASET = "synthetic-seed42"
PERIOD = Period(datetime(2023, 1, 31, tzinfo=TZ), datetime(2023, 2, 2, tzinfo=TZ), 0.5,
                BUILDING.ocp.ts_s)
TRAIN_STEP = PERIOD.warmup_steps + PERIOD.steps_per_day   # 1 February, local
S1 = RunSpec("S1", 2023, PERIOD, DATASET)
THETA_ATOL_K = 1e-6
# (service, the run's step after which its master is killed): the estimator before S1's
# training, the others anywhere; each kill waits until the previous service is back.
KILLS = (("datastore", 10), ("twin", 30), ("estimator", 50), ("controller", TRAIN_STEP + 10))
FUZZ_SEED = 20261215


@pytest.fixture(scope="module")
def settings(tmp_path_factory: pytest.TempPathFactory, with_datasets) -> OrchestratorSettings:
    return OrchestratorSettings(data_dir=with_datasets(tmp_path_factory.mktemp("faults")),
                                ready_timeout_s=180,
                                controller_workers=2)


@pytest.fixture(scope="module")
def stack(settings: OrchestratorSettings) -> Iterator[ServiceHandles]:
    with stack_on_free_ports(settings) as handles:
        yield handles


_clients = stack_clients


def _run(settings: OrchestratorSettings, stack: ServiceHandles, spec: RunSpec, tag: str,
         progress: Callable[[StepProgress], None] | None = None) -> str:
    clients = _clients(settings, stack)
    try:
        driver = RunDriver(clients, BUILDING, settings.data_dir,
                           options=RunOptions(seed=42, tag=tag), retry_timeout_s=120,
                           progress=progress)
        run = driver.run(spec)
        assert run.status.value == "finished"
        return run.run_id
    finally:
        clients.close()


def _steps(settings: OrchestratorSettings, stack: ServiceHandles, run_id: str) -> list[StepRecord]:
    clients = _clients(settings, stack)
    try:
        return clients.datastore.read_steps(run_id)
    finally:
        clients.close()


@dataclass
class Solo:
    run_id: str
    records: list[StepRecord]


@pytest.fixture(scope="module")
def solo(settings: OrchestratorSettings, stack: ServiceHandles) -> Solo:
    """S1 run alone, undisturbed: the reference."""
    run_id = _run(settings, stack, S1, "solo")
    return Solo(run_id, _steps(settings, stack, run_id))


def _theta(records: list[StepRecord]) -> np.ndarray:
    return np.array([r.theta_degc for r in records])


def _assert_every_step_once(records: list[StepRecord]) -> None:
    np.testing.assert_array_equal([r.step for r in records], np.arange(PERIOD.n_steps))


@dataclass
class Killer:
    """Kills each service's master in turn as the run passes its step; times the restarts."""

    stack: ServiceHandles
    step: int = 0
    done: threading.Event = field(default_factory=threading.Event)
    log: list[dict[str, Any]] = field(default_factory=list)
    error: BaseException | None = None

    def progress(self, p: StepProgress) -> None:
        self.step = max(self.step, p.step)

    def run(self) -> None:
        try:
            for name, at in KILLS:
                while self.step < at and not self.done.is_set():
                    time.sleep(0.01)
                if self.done.is_set():
                    raise AssertionError(f"the run ended before {name} was killed at {at}")
                old = self.stack.refresh().services[name]
                t0 = time.monotonic()
                os.kill(old.pid, signal.SIGKILL)
                killed_at = self.step
                while True:
                    s = self.stack.refresh().services[name]
                    if s.pid != old.pid and s.state == "running":
                        break
                    if time.monotonic() - t0 > 120:
                        raise AssertionError(f"{name} was not restarted")
                    time.sleep(0.05)
                self.log.append({"service": name, "killed_after_step": killed_at,
                                 "old_pid": old.pid, "new_pid": s.pid,
                                 "back_in_s": round(time.monotonic() - t0, 2)})
        except BaseException as exc:   # re-raised in the test's thread
            self.error = exc


def test_each_master_killed_mid_run(stack: ServiceHandles, settings: OrchestratorSettings,
                                    solo: Solo) -> None:
    before = {n: s.restarts for n, s in stack.refresh().services.items()}
    killer = Killer(stack)
    thread = threading.Thread(target=killer.run)
    thread.start()
    t0 = time.monotonic()
    try:
        run_id = _run(settings, stack, S1, "faults", progress=killer.progress)
    finally:
        killer.done.set()
        thread.join(timeout=180)
    wall_s = time.monotonic() - t0
    assert killer.error is None, killer.error
    assert [k["service"] for k in killer.log] == [n for n, _ in KILLS]
    records = _steps(settings, stack, run_id)
    _assert_every_step_once(records)
    ref = solo.records
    diff_k = float(np.abs(_theta(records) - _theta(ref)).max())
    assert diff_k <= THETA_ATOL_K, diff_k
    assert [r.model_version is not None for r in records] == \
        [r.model_version is not None for r in ref]          # trained at 1 February, as alone
    assert all(not r.degraded for r in records[TRAIN_STEP:]), \
        [(r.step, r.degraded) for r in records if r.degraded]
    after = stack.refresh().services
    for name, _ in KILLS:
        assert after[name].restarts == before[name] + 1, (name, after[name])
        assert after[name].last_exit is not None and after[name].last_exit["signal"] == "SIGKILL"
    cmp = compare_runs(ref, records, run_a=solo.run_id, run_b=run_id)
    print(json.dumps({"fault_test": {"wall_s": round(wall_s, 1), "kills": killer.log,
                                     "max_theta_diff_k": diff_k,
                                     "bit_identical": cmp.identical}}, indent=1))


# --- the fuzzer ---------------------------------------------------------------------------

JUNK_TEXT = ["", "x", "0", "-1", "99999999999999999999", "1e999", "NaN", "-inf", "null",
             "../../etc/passwd", "%00", "a" * 300, "é中", "S0-2023", "true", " ", "{}"]
JUNK_VALUES: list[Any] = [None, True, False, 0, -1, -(10 ** 30), 10 ** 30, 1e308, -1e308,
                          0.5, "", "x" * 1000, [], {}, [1, 2, 3], {"a": None}, "NaN",
                          "2023-01-01T00:00:00+00:00", "0130-01-01T00:00:00Z", -99999]
OTHER_METHODS = ["GET", "POST", "PUT", "PATCH", "DELETE"]


@dataclass
class Operation:
    service: str
    base: str
    method: str
    path: str
    query: list[str]
    body_props: list[str] | None


def _operations(stack: ServiceHandles) -> list[Operation]:
    ops = []
    for name in SERVICE_ORDER:
        base = stack.url(name)
        spec = httpx.get(f"{base}/openapi.json", timeout=10).json()
        schemas = spec.get("components", {}).get("schemas", {})
        for path, item in spec["paths"].items():
            for method, op in item.items():
                if method.upper() not in OTHER_METHODS:
                    continue
                query = [p["name"] for p in op.get("parameters", []) if p.get("in") == "query"]
                props = None
                body = op.get("requestBody", {}).get("content", {}).get("application/json")
                if body is not None:
                    ref = body.get("schema", {}).get("$ref", "")
                    props = list(schemas.get(ref.rsplit("/", 1)[-1], {}).get("properties", {}))
                ops.append(Operation(name, base, method.upper(), path, query, props))
    return ops


def _junk_value(rng: random.Random, depth: int = 0) -> Any:
    r = rng.random()
    if depth < 2 and r < 0.15:
        return [_junk_value(rng, depth + 1) for _ in range(rng.randint(0, 5))]
    if depth < 2 and r < 0.25:
        return {rng.choice(JUNK_TEXT): _junk_value(rng, depth + 1) for _ in range(rng.randint(0, 3))}
    return rng.choice(JUNK_VALUES)


def _request(rng: random.Random, op: Operation, token: str) -> httpx.Request:
    path = op.path
    while "{" in path:
        start, end = path.index("{"), path.index("}")
        path = path[:start] + httpx.URL(rng.choice(JUNK_TEXT) or "x").raw_path.decode() + \
            path[end + 1:]
    method = op.method if rng.random() > 0.1 else rng.choice(OTHER_METHODS)
    params = {q: rng.choice(JUNK_TEXT) for q in op.query if rng.random() < 0.7}
    headers = {"Authorization": f"Bearer {token if rng.random() > 0.1 else 'wrong'}"}
    content: bytes | None = None
    if op.body_props is not None or method in ("POST", "PUT", "PATCH"):
        r = rng.random()
        if op.body_props and r < 0.6:   # the schema's fields with junk values
            obj = {p: _junk_value(rng) for p in op.body_props if rng.random() < 0.8}
            content = json.dumps(obj).replace('"1e999"', "1e999").encode()
        elif r < 0.85:
            content = json.dumps(_junk_value(rng)).encode()
        else:
            content = rng.choice([b"{", b"\xff\xfe", b"[" * 500, b"x" * 20000])
        headers["Content-Type"] = "application/json" if rng.random() > 0.1 else "text/plain"
    return httpx.Request(method, f"{op.base}{path}", params=params, headers=headers,
                         content=content)


@dataclass
class Fuzzer:
    stack: ServiceHandles
    stop: threading.Event = field(default_factory=threading.Event)
    statuses: Counter[str] = field(default_factory=Counter)
    server_errors: list[tuple[str, str, str, int]] = field(default_factory=list)
    transport_errors: list[str] = field(default_factory=list)

    def run(self) -> None:
        rng = random.Random(FUZZ_SEED)
        ops = _operations(self.stack)
        with httpx.Client(timeout=30) as http:
            while not self.stop.is_set():
                op = rng.choice(ops)
                req = _request(rng, op, self.stack.api_token)
                try:
                    res = http.send(req)
                except httpx.HTTPError as exc:
                    self.transport_errors.append(f"{req.method} {req.url}: {exc!r}")
                    continue
                self.statuses[f"{op.service} {res.status_code // 100}xx"] += 1
                if res.status_code >= 500:
                    self.server_errors.append((op.service, req.method, op.path,
                                               res.status_code))
                time.sleep(0.005)


def test_a_fuzzer_beside_two_runs_changes_neither(stack: ServiceHandles,
                                                  settings: OrchestratorSettings,
                                                  solo: Solo) -> None:
    before = {n: (s.pid, s.restarts) for n, s in stack.refresh().services.items()}
    fuzzer = Fuzzer(stack)
    errors: list[BaseException] = []
    runs: dict[str, str] = {}

    def drive(tag: str) -> None:
        try:
            runs[tag] = _run(settings, stack, S1, tag)
        except BaseException as exc:   # re-raised below, in the test's thread
            errors.append(exc)

    fuzz = threading.Thread(target=fuzzer.run)
    fuzz.start()
    t0 = time.monotonic()
    threads = [threading.Thread(target=drive, args=(tag,)) for tag in ("fuzzA", "fuzzB")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=480)
    fuzzer.stop.set()
    fuzz.join(timeout=60)
    wall_s = time.monotonic() - t0
    assert not errors, errors
    n_requests = sum(fuzzer.statuses.values())
    assert n_requests > 200, fuzzer.statuses
    assert fuzzer.transport_errors == []            # every request got an HTTP answer
    assert fuzzer.server_errors == [], Counter(fuzzer.server_errors)
    assert {n: (s.pid, s.restarts) for n, s in stack.refresh().services.items()} == before
    assert len(runs) == 2
    for run_id in runs.values():
        records = _steps(settings, stack, run_id)
        _assert_every_step_once(records)
        assert float(np.abs(_theta(records) - _theta(solo.records)).max()) <= THETA_ATOL_K
        cmp = compare_runs(solo.records, records, run_a=solo.run_id, run_b=run_id)
        assert cmp.identical, cmp.to_json()
    print(json.dumps({"fuzz_test": {"wall_s": round(wall_s, 1), "requests": n_requests,
                                    "by_status": dict(sorted(fuzzer.statuses.items())),
                                    "server_errors": Counter(
                                        f"{s} {m} {p} {c}" for s, m, p, c
                                        in fuzzer.server_errors)}}, indent=1))
