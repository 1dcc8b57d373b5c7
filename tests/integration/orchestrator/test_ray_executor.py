"""The study on a Ray cluster of two nodes on loopback (issue 15).

Both tests start a two-node Ray cluster on this machine (``ray.cluster_utils.Cluster``: a
head and a worker node, each its own raylet, as ``ray start --head`` and ``ray start
--address …`` would), a fresh PostgreSQL database as the shared datastore, and short runs
(four days, one of warm-up, across the January/February boundary, so S2 trains twice).

* the runs of two seeds on Ray give step records identical, bit for bit, to the same runs
  with the local executor;
* a worker node killed mid-run: the study completes, the run it carried resumes on the
  head node from its kept snapshot, and every step is recorded exactly once, equal to the
  local executor's.

A few minutes on two cores; run them with ``EMS_RAY_TESTS=1 pytest -m ray
tests/integration/orchestrator/test_ray_executor.py`` (Ray: ``pip install -e ".[ray]"``).
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from services.orchestrator.run.runner import RunDriver, RunOptions, StackClients
from services.orchestrator.run.scenarios import RunSpec, quick_period
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack.processes import (
    ServiceSpec,
    free_ports,
    start_services,
    stop_services,
)
from services.orchestrator.study.records import compare_runs
from services.orchestrator.study.study import run_all
from shared.building import Building, load_building
from shared.clients.datastore import DatastoreClient
from shared.errors import NotFound

pytestmark = [
    pytest.mark.ray, pytest.mark.postgres, pytest.mark.slow,
    pytest.mark.skipif(os.environ.get("EMS_RAY_TESTS") != "1",
                       reason="starts a Ray cluster and many stacks: EMS_RAY_TESTS=1"),
]
ray = pytest.importorskip("ray")
psycopg = pytest.importorskip("psycopg")
from ray.cluster_utils import Cluster  # noqa: E402

from services.orchestrator.study.ray_executor import TaskConfig, run_all_ray  # noqa: E402

PG_DSN = "postgresql://postgres@127.0.0.1:5432/"
TAG = "raytest"


@pytest.fixture
def database() -> Iterator[str]:
    name = f"resems_ray_{uuid.uuid4().hex[:10]}"
    try:
        admin = psycopg.connect(PG_DSN + "test", connect_timeout=3, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL unreachable: {exc}")
    admin.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    finally:
        admin.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.close()


@pytest.fixture
def cluster() -> Iterator[tuple[Cluster, Any]]:
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    worker = c.add_node(num_cpus=1)
    c.wait_for_nodes()
    ray.init(address=c.address, log_to_driver=False)
    try:
        yield c, worker
    finally:
        ray.shutdown()
        c.shutdown()


def _specs(building: Building, seeds: list[int], days: int = 3) -> list[RunSpec]:
    out = []
    for seed in seeds:
        ds = f"synthetic-seed{seed}"
        out.append(RunSpec("S0", 2022, quick_period(2022, building, start_day=30, days=days,
                                                    warmup_days=1), ds))
        out.append(RunSpec("S2", 2023, quick_period(2023, building, start_day=30, days=days,
                                                    warmup_days=1), ds, needs=(("S0", 2022),)))
    return out


def _options(spec: RunSpec) -> RunOptions:
    return RunOptions(seed=int(spec.dataset.removeprefix("synthetic-seed")), tag=TAG)


def _local_reference(specs: list[RunSpec], building: Building, data_dir: Path,
                     database_url: str | None = None) -> dict[str, list]:
    """The same runs with the local executor (threads, one stack), their step records."""
    settings = OrchestratorSettings(data_dir=data_dir, database_url=database_url)
    specs_ = [ServiceSpec.default(n, p) for n, p in
              zip(("datastore", "estimator", "twin", "controller"), free_ports(4), strict=True)]
    handles = start_services(settings, specs=specs_, write_state=False)
    try:
        live = settings.model_copy(update={"api_token": handles.api_token,
                                           **handles.client_urls().model_dump()})
        made: list[StackClients] = []

        def make(stop: threading.Event, spec: RunSpec) -> RunDriver:
            made.append(StackClients.from_settings(live))
            return RunDriver(made[-1], building, data_dir, options=_options(spec), stop=stop)

        outcome = run_all(specs, make, workers=2)
        for c in made:
            c.close()
        ds = DatastoreClient(handles.url("datastore"), token=handles.api_token)
        try:
            return {r.run_id: ds.read_steps(r.run_id) for r in outcome.runs.values()}
        finally:
            ds.close()
    finally:
        stop_services(handles)


@pytest.fixture
def reader(database: str, tmp_path: Path) -> Iterator[DatastoreClient]:
    """A datastore on the shared database for the test's reads (it also creates the schema
    before any node writes)."""
    settings = OrchestratorSettings(data_dir=tmp_path / "driver", database_url=database)
    settings.data_dir.mkdir()
    handles = start_services(settings, specs=[ServiceSpec.default("datastore", free_ports(1)[0])],
                             write_state=False)
    try:
        ds = DatastoreClient(handles.url("datastore"), token=handles.api_token)
        try:
            yield ds
        finally:
            ds.close()
    finally:
        stop_services(handles)


def _steps_so_far(ds: DatastoreClient, run_id: str) -> int:
    try:
        return len(ds.read_steps(run_id))
    except NotFound:
        return 0


def test_two_seeds_on_two_nodes_equal_the_local_executor(
        cluster: tuple[Cluster, Any], database: str, reader: DatastoreClient,
        tmp_path: Path) -> None:
    building = load_building()
    specs = _specs(building, [42, 43])
    seen: list[str] = []
    outcome = run_all_ray(specs, _options, TaskConfig(database_url=database,
                                                      node_dir=str(tmp_path / "nodes")),
                          progress=seen.append)
    assert {r.run_id for r in outcome.runs.values()} == {_options(s).run_id(s) for s in specs}
    nodes = {line.split("on node ")[1].split()[0] for line in seen}
    assert len(nodes) == 2, seen                          # both nodes ran runs
    local = _local_reference(specs, building, tmp_path / "local")
    for run_id, records in local.items():
        cmp = compare_runs(records, reader.read_steps(run_id), run_a=run_id, run_b=run_id)
        assert cmp.identical, (run_id, cmp.first_step, cmp.first_leaves)
        assert len(records) == specs[0].period.n_steps


def test_a_killed_worker_node_resumes_elsewhere_and_doubles_no_step(
        cluster: tuple[Cluster, Any], database: str, reader: DatastoreClient,
        tmp_path: Path) -> None:
    c, worker = cluster
    building = load_building()
    specs = [s for s in _specs(building, [42], days=5) if s.scenario == "S0"]
    specs.append(RunSpec("S0", 2023, specs[0].period, specs[0].dataset))
    seen: list[str] = []
    box: dict[str, object] = {}

    def study() -> None:
        try:
            box["outcome"] = run_all_ray(
                specs, _options, TaskConfig(database_url=database, node_dir=str(tmp_path / "n"),
                                            snapshot_every=24),
                progress=seen.append)
        except BaseException as exc:   # reported below
            box["error"] = exc

    runner = threading.Thread(target=study)
    runner.start()
    run_ids = [_options(s).run_id(s) for s in specs]
    deadline = time.monotonic() + 400
    while time.monotonic() < deadline:            # both runs well under way, one per node
        if min(_steps_so_far(reader, r) for r in run_ids) > 80:
            break
        time.sleep(3)
    else:
        pytest.fail("the runs did not get going")
    c.remove_node(worker, allow_graceful=False)
    runner.join(timeout=900)
    assert not runner.is_alive()
    assert "error" not in box, box.get("error")
    assert any("resumed from step" in line for line in seen), seen
    local = _local_reference(specs, building, tmp_path / "local")
    for run_id in run_ids:
        records = reader.read_steps(run_id)
        assert [r.step for r in records] == list(range(specs[0].period.n_steps))  # each once
        cmp = compare_runs(local[run_id], records, run_a=run_id, run_b=run_id)
        assert cmp.identical, (run_id, cmp.first_step, cmp.first_leaves)
