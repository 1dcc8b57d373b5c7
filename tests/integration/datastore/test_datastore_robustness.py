"""Concurrent writers lose nothing; a killed datastore process loses no committed step.

Runs against an SQLite file and PostgreSQL, with threads in one app and with several
uvicorn processes on one database.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx

from services.datastore.settings import DatastoreSettings
from services.datastore.synthetic import synthetic_steps
from services.orchestrator.processes import free_ports
from shared.clients.datastore import DatastoreClient
from shared.errors import Unavailable
from shared.schemas.datastore import RunCreate, StepRecord

STARTUP_TIMEOUT_S = 30.0


@contextmanager
def datastore_process(settings: DatastoreSettings) -> Iterator[tuple[subprocess.Popen, str]]:
    """A uvicorn datastore process on the given database; yields (process, base URL)."""
    port = free_ports(1)[0]
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMS_")}
    env.update(EMS_DATA_DIR=str(settings.data_dir),
               EMS_DATABASE_URL=settings.resolved_database_url())
    if settings.db_schema:
        env["EMS_DB_SCHEMA"] = settings.db_schema
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "services.datastore.app:create_app",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"datastore exited: {proc.stderr.read().decode()[-2000:]}")
            try:
                if httpx.get(f"{url}/ready", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("datastore did not become ready")
            time.sleep(0.1)
        yield proc, url
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        proc.stderr.close()


def _create(client: DatastoreClient, run_id: str, tag: str) -> str:
    return client.create_run(RunCreate(run_id=run_id, scenario=tag, year=2022, dataset="d",
                                       building_fingerprint="f", code_version="v")).run_id


def _write_one_by_one(client: DatastoreClient, run_id: str, recs: list[StepRecord],
                      errors: list[BaseException]) -> None:
    try:
        for rec in recs:
            client.write_steps(run_id, [rec])
    except BaseException as exc:  # reported by the test thread
        errors.append(exc)


def _write_batches(client: DatastoreClient, run_id: str, recs: list[StepRecord],
                   size: int, errors: list[BaseException]) -> None:
    try:
        for i in range(0, len(recs), size):
            client.write_steps(run_id, recs[i:i + size])
    except BaseException as exc:
        errors.append(exc)


def _run_threads(targets: list[tuple]) -> list[BaseException]:
    errors: list[BaseException] = []
    threads = [threading.Thread(target=f, args=(*args, errors)) for f, *args in targets]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    return errors


def test_concurrent_threads_lose_nothing(client, tag):
    a, b, c = (_create(client, f"{tag}-{x}", tag) for x in "abc")
    recs = synthetic_steps(120, seed=21, horizon=4)
    errors = _run_threads([
        (_write_one_by_one, client, a, recs[:60]),
        (_write_batches, client, b, recs, 7),
        # two writers of the same run with overlapping steps: idempotent, no error
        (_write_batches, client, c, recs[:90], 9),
        (_write_batches, client, c, recs[30:], 11),
        (_write_one_by_one, client, a, recs[40:120]),
    ])
    assert errors == []
    for run_id in (a, b, c):
        assert client.read_steps(run_id) == recs
        assert client.run_status(run_id).last_step == 119


def test_two_service_processes_share_one_database(settings, tag):
    recs = synthetic_steps(80, seed=22, horizon=4)
    with datastore_process(settings) as (_, url1), datastore_process(settings) as (_, url2):
        c1, c2 = DatastoreClient(url1), DatastoreClient(url2)
        a, b = _create(c1, f"{tag}-a", tag), _create(c2, f"{tag}-b", tag)
        assert _create(c2, a, tag) == a  # the other process sees it: same run, no conflict
        errors = _run_threads([
            (_write_one_by_one, c1, a, recs[:50]),
            (_write_one_by_one, c2, b, recs),
            (_write_batches, c2, a, recs[20:], 5),
            (_write_batches, c1, b, recs[::-1], 13),
        ])
        assert errors == []
        for run_id in (a, b):
            assert c1.read_steps(run_id) == recs
            assert c2.run_status(run_id).last_step == 79
        c1.close()
        c2.close()


def test_killed_process_loses_no_committed_step(settings, tag):
    recs = synthetic_steps(400, seed=23, horizon=48)
    acked: list[int] = []
    stop = threading.Event()
    with datastore_process(settings) as (proc, url):
        client = DatastoreClient(url, timeout_s=10)
        run = _create(client, f"{tag}-k", tag)

        def writer() -> None:
            for rec in recs:
                if stop.is_set():
                    return
                try:
                    client.write_steps(run, [rec])
                except Unavailable:
                    return
                acked.append(rec.step)

        t = threading.Thread(target=writer)
        t.start()
        while len(acked) < 40:
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)  # kill -9 while the writer is mid-stream
        proc.wait(10)
        stop.set()
        t.join(30)
        client.close()
    assert 40 <= len(acked) < len(recs)
    with datastore_process(settings) as (_, url):
        client = DatastoreClient(url)
        stored = client.read_steps(run)
        n = len(stored)
        assert n >= len(acked)  # an unacknowledged in-flight write may also have committed
        assert stored == recs[:n]
        assert client.run_status(run).last_step == n - 1
        # resume: rewriting everything is a no-op for what is stored
        res = client.write_steps(run, recs)
        assert (res.unchanged, res.written, res.last_step) == (n, len(recs) - n, len(recs) - 1)
        client.close()
