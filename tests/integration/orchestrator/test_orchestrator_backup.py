"""Backup and restore of the store and the registry (``services.orchestrator.stack.backup``).

SQLite's online backup under a concurrent writer is a transaction-consistent snapshot; a round
trip through SQLite files and through PostgreSQL (``pg_dump``/``pg_restore``, skipped when the
server or the tools are absent) gives back every run, step, version, alias move and artifact;
a damaged backup or a non-empty target is refused with nothing written.
"""

from __future__ import annotations

import shutil
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import psycopg
import pytest
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from services.datastore.settings import DatastoreSettings
from services.estimator.registry import ArtifactStore, Registry, make_engine
from services.orchestrator.stack import backup as bk
from shared.building import load_building
from shared.clients.datastore import DatastoreClient
from shared.errors import Conflict, InvalidInput
from shared.schemas.datastore import RunCreate
from shared.schemas.estimator import ModelVersion, Selection

from orchestrator_records import make_records  # isort: skip

PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
PG_DSN = "postgresql://postgres@127.0.0.1:5432/test"
BUILDING = load_building()
ROWS_PER_TX = 10


def test_online_sqlite_backup_is_a_transaction_snapshot(tmp_path: Path) -> None:
    db = tmp_path / "live.db"
    con = sqlite3.connect(db, isolation_level=None)
    con.execute("PRAGMA journal_mode=WAL")
    con.execute("CREATE TABLE t (i INTEGER PRIMARY KEY, tx INTEGER NOT NULL)")
    stop = threading.Event()
    written = [0]

    def writer() -> None:
        w = sqlite3.connect(db, isolation_level=None, timeout=30)
        tx = 0
        while not stop.is_set():
            w.execute("BEGIN IMMEDIATE")
            w.executemany("INSERT INTO t (tx) VALUES (?)", [(tx,)] * ROWS_PER_TX)
            w.execute("COMMIT")
            tx += 1
            written[0] = tx
        w.close()

    thread = threading.Thread(target=writer)
    thread.start()
    counts = []
    try:
        for i in range(5):
            while written[0] < 20 * (i + 1):
                time.sleep(0.001)   # let the writer run (a bare spin holds the GIL)
            out = tmp_path / f"copy{i}.sqlite"
            bk.sqlite_online_backup(db, out)
            c = sqlite3.connect(out)
            n, txs = c.execute("SELECT count(*), count(DISTINCT tx) FROM t").fetchone()
            assert c.execute("PRAGMA journal_mode").fetchone()[0] == "delete"  # standalone
            assert not Path(f"{out}-wal").exists()
            c.close()
            assert n == ROWS_PER_TX * txs  # whole transactions only
            counts.append(n)
    finally:
        stop.set()
        thread.join()
    assert counts == sorted(counts) and counts[0] > 0


# --- round trip -------------------------------------------------------------------------------


@dataclass
class Target:
    locs: bk.StoreLocations
    datastore: DatastoreSettings
    registry_url: str


def _pg_schemas() -> Iterator[tuple[str, str]]:
    if shutil.which("pg_dump") is None or shutil.which("pg_restore") is None:
        pytest.skip("pg_dump/pg_restore are not installed")
    try:
        admin = psycopg.connect(PG_DSN, connect_timeout=3, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL unreachable at {PG_DSN}: {exc}")
    ds, reg = (f"ems_bk_{uuid.uuid4().hex[:10]}" for _ in range(2))
    admin.execute(f'CREATE SCHEMA "{reg}"')
    try:
        yield ds, reg
    finally:
        for s in (ds, reg):
            admin.execute(f'DROP SCHEMA IF EXISTS "{s}" CASCADE')
        admin.close()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def targets(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Target, Target]]:
    """The source and the restore target: two data directories, or PostgreSQL schemas that
    are dropped between backup and restore (the same names: pg_dump keeps them)."""
    def target(data: Path, db_url: str | None, schema: str | None, reg_url: str | None
               ) -> Target:
        ds = DatastoreSettings(data_dir=data, database_url=db_url, db_schema=schema,
                               api_token=None)
        reg = reg_url or f"sqlite:///{data / 'estimator-registry.sqlite'}"
        locs = bk.StoreLocations(datastore_url=ds.resolved_database_url(),
                                 datastore_schema=schema, registry_url=reg,
                                 artifact_dir=data / "estimator" / "artifacts")
        return Target(locs, ds, reg)

    if request.param == "sqlite":
        yield (target(tmp_path / "a", None, None, None), target(tmp_path / "b", None, None, None))
        return
    gen = _pg_schemas()
    ds_schema, reg_schema = next(gen)
    reg_url = f"{PG_URL}?options=-csearch_path%3D{reg_schema}"
    yield (target(tmp_path / "a", PG_URL, ds_schema, reg_url),
           target(tmp_path / "b", PG_URL, ds_schema, reg_url))
    gen.close()


def _draft(name: str) -> ModelVersion:
    t0 = datetime(2023, 1, 1, tzinfo=UTC)
    return ModelVersion(
        name=name, version=0, created_utc=t0, code_version="0.1.0", building_fingerprint="fp",
        zone_names=["z1"], selections=[Selection(run_id="S0-2023")],
        resolved_selections=[Selection(run_id="S0-2023", start_utc=t0, end_utc=t0)],
        holdout_fraction=0.2, refit_full=False, seed=1, n_rows=10, n_train=8, n_holdout=2,
        rows_per_run={"S0-2023": 10}, data_start_utc=t0, data_end_utc=t0,
        data_fingerprint_sha256="0" * 64, groups=[])


def _fill(t: Target) -> dict:
    with TestClient(create_app(t.datastore)) as tc:
        client = DatastoreClient(http=tc)
        for sc in ("S0", "S1"):
            client.create_run(RunCreate(run_id=f"{sc}-2023", scenario=sc, year=2023,
                                        dataset="synthetic-seed42", code_version="0.1.0",
                                        building_fingerprint=BUILDING.fingerprint()))
            client.write_steps(f"{sc}-2023", make_records(BUILDING, seed=len(sc), n_steps=60,
                                                          warmup=20))
    engine = make_engine(t.registry_url)
    reg = Registry(engine)
    store = ArtifactStore(t.locs.artifact_dir)
    refs = [store.put(f"model bytes {i}".encode(), "npz") for i in range(2)]
    for _ in refs:
        reg.create_version(_draft("S1-2023"))
    reg.set_alias("S1-2023", "active", 1)
    reg.set_alias("S1-2023", "active", 2)
    engine.dispose()
    return _read(t)


def _read(t: Target) -> dict:
    with TestClient(create_app(t.datastore)) as tc:
        client = DatastoreClient(http=tc)
        runs = {r.run_id: r.model_dump(mode="json") for r in client.list_runs()}
        steps = {rid: [s.model_dump(mode="json") for s in client.read_steps(rid)] for rid in runs}
    engine = make_engine(t.registry_url)
    reg = Registry(engine)
    versions = [v.model_dump(mode="json") for v in reg.list_versions("S1-2023")]
    alias = reg.get_alias("S1-2023", "active").model_dump(mode="json")
    history = reg.alias_history("S1-2023", "active")
    engine.dispose()
    artifacts = {p.name: p.read_bytes() for p in bk._artifact_files(t.locs.artifact_dir)}
    return {"runs": runs, "steps": steps, "versions": versions, "alias": alias,
            "history": history, "artifacts": artifacts}


def _drop_pg(t: Target) -> None:
    with psycopg.connect(PG_DSN, autocommit=True) as admin:
        admin.execute(f'DROP SCHEMA IF EXISTS "{t.locs.datastore_schema}" CASCADE')
        reg_schema = t.registry_url.rsplit("%3D", 1)[-1]
        admin.execute(f'DROP SCHEMA IF EXISTS "{reg_schema}" CASCADE')
        admin.execute(f'CREATE SCHEMA "{reg_schema}"')


def test_round_trip(targets: tuple[Target, Target], tmp_path: Path) -> None:
    source, target = targets
    before = _fill(source)
    assert len(before["steps"]["S1-2023"]) == 60 and len(before["artifacts"]) == 2
    manifest = bk.backup(source.locs, tmp_path / "backup")
    assert manifest["parts"]["datastore"]["rows"] == {"runs": 2, "steps": 120}
    assert manifest["parts"]["registry"]["rows"] == {"models": 1, "versions": 2,
                                                     "alias_events": 2}
    assert manifest["parts"]["registry"]["revision"] == "0003"   # + estimator_trainings
    with pytest.raises(Conflict, match="not empty"):
        bk.backup(source.locs, tmp_path / "backup")
    if source.locs.datastore_url.startswith("postgresql"):
        with pytest.raises(Conflict, match="already hold"):   # the source still has it all
            bk.restore(tmp_path / "backup", target.locs)
        _drop_pg(source)
    bk.restore(tmp_path / "backup", target.locs)
    assert _read(target) == before
    with pytest.raises(Conflict, match="already hold"):
        bk.restore(tmp_path / "backup", target.locs)
    bk.restore(tmp_path / "backup", target.locs, force=True)  # replaces, the same again
    assert _read(target) == before


def test_a_damaged_backup_is_refused_and_nothing_written(tmp_path: Path) -> None:
    data, empty = tmp_path / "a", tmp_path / "b"
    locs = bk.StoreLocations.of(data)
    _fill(Target(locs, DatastoreSettings(data_dir=data, database_url=None, db_schema=None,
                                         api_token=None), locs.registry_url))
    bk.backup(locs, tmp_path / "backup")
    art = next((tmp_path / "backup" / bk.ARTIFACTS_DIR_NAME).iterdir())
    art.chmod(0o644)
    art.write_bytes(art.read_bytes() + b"!")
    with pytest.raises(InvalidInput, match=f"artifact {art.name}"):
        bk.restore(tmp_path / "backup", bk.StoreLocations.of(empty))
    assert not empty.exists() or not any(empty.rglob("*"))
