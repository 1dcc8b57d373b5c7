"""``ems backup DIR`` and ``ems restore DIR``: the store and the model registry (DESIGN §10).

What is saved: the datastore's database (every run and step record), the estimator's registry
metadata (versions, lineage, aliases and their history) and the registry's artifact files —
everything a study report and a prediction are made from.

* SQLite (``ems up``'s default): SQLite's online backup API (``sqlite3.Connection.backup``),
  a consistent snapshot while the services keep writing (WAL lets them go on); the copy is
  checked with ``PRAGMA integrity_check`` and saved as a standalone rollback-journal file.
* PostgreSQL: ``pg_dump --format=custom`` (the datastore's schema, or the database without
  the registry's tables; the registry's ``estimator_*`` tables) and ``pg_restore --clean``.
* Artifacts are content-addressed and immutable: copied after the registry's snapshot, so
  every version the snapshot holds has its files (an artifact is written before its version).

``DIR/manifest.json`` lists every file with its sha256 and size, the schema revisions and the
row counts; ``restore`` verifies every checksum before it writes anything, refuses to
overwrite a store that already holds data (``force`` overrides) and refuses while a stack
runs on the target data directory. A restored store older than the code is migrated by the
services when they start, like any other.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from shared.errors import Conflict, InvalidInput, Unavailable

BACKUP_VERSION = 1
MANIFEST_NAME = "manifest.json"
ARTIFACTS_DIR_NAME = "artifacts"
REGISTRY_TABLES = "estimator_*"
"""The registry's tables (and sequences) in a database it may share with the datastore."""
HASH_CHUNK_BYTES = 1 << 20
PG_TIMEOUT_S = 3600.0


@dataclass(frozen=True)
class StoreLocations:
    """Where a data directory's store and registry live."""

    datastore_url: str
    datastore_schema: str | None
    registry_url: str
    artifact_dir: Path

    @classmethod
    def of(cls, data_dir: Path, *, datastore_url: str | None = None) -> StoreLocations:
        """The locations the services of ``data_dir`` use: their settings (``EMS_*``), the
        datastore URL a running stack was started with taking precedence."""
        from services.orchestrator.stack.processes import SERVICE_SETTINGS, by_path

        data_dir = data_dir.resolve()
        ds = by_path(SERVICE_SETTINGS["datastore"])(data_dir=data_dir)
        est = by_path(SERVICE_SETTINGS["estimator"])(data_dir=data_dir)
        return cls(datastore_url=datastore_url or ds.resolved_database_url(),
                   datastore_schema=ds.db_schema, registry_url=est.registry_url,
                   artifact_dir=est.artifact_dir.resolve())


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(HASH_CHUNK_BYTES):
            h.update(chunk)
    return h.hexdigest()


def _backend(url: str) -> str:
    name = sa.make_url(url).get_backend_name()
    if name not in ("sqlite", "postgresql"):
        raise InvalidInput(f"cannot back up a {name} database: sqlite or postgresql")
    return name


def _sqlite_path(url: str) -> Path:
    database = sa.make_url(url).database
    if not database or database == ":memory:":
        raise InvalidInput(f"{url} is not an SQLite file")
    return Path(database)


def _libpq_url(url: str) -> str:
    """The SQLAlchemy URL as a libpq connection URI (for pg_dump / pg_restore)."""
    u = sa.make_url(url).set(drivername="postgresql")
    return u.render_as_string(hide_password=False)


def _pg_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise Unavailable(f"{name} not found: install the PostgreSQL client tools "
                          "(Debian: postgresql-client) to back up or restore PostgreSQL")
    return path


def _run(cmd: list[str]) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=PG_TIMEOUT_S, check=False)
    if done.returncode != 0:
        raise Unavailable(f"{Path(cmd[0]).name} failed (exit {done.returncode}): "
                          f"{done.stderr.strip()[-2000:]}")


# --- what a database holds ------------------------------------------------------------------


@contextlib.contextmanager
def _engine(url: str, schema: str | None = None) -> Iterator[sa.Engine]:
    args: dict[str, Any] = {}
    if schema and _backend(url) == "postgresql":
        args["options"] = f"-csearch_path={schema}"
    engine = sa.create_engine(url, connect_args=args, poolclass=sa.pool.NullPool)
    try:
        yield engine
    finally:
        engine.dispose()


def _counts(url: str, tables: Mapping[str, str], schema: str | None = None) -> dict[str, int]:
    """Rows per table ({label: table}); tables that do not exist are left out."""
    out: dict[str, int] = {}
    with _engine(url, schema) as engine, engine.connect() as conn:
        present = set(sa.inspect(conn).get_table_names())
        for label, table in tables.items():
            if table in present:
                out[label] = int(conn.execute(sa.text(f"SELECT count(*) FROM {table}")).scalar()
                                 or 0)
    return out


DATASTORE_TABLES = {"runs": "runs", "steps": "steps"}
REGISTRY_COUNT_TABLES = {"models": "estimator_models", "versions": "estimator_versions",
                         "alias_events": "estimator_alias_events"}


def _revision(url: str, table: str, schema: str | None = None) -> str | None:
    with _engine(url, schema) as engine, engine.connect() as conn:
        if table not in sa.inspect(conn).get_table_names():
            return None
        v = conn.execute(sa.text(f"SELECT version_num FROM {table}")).scalar()
        return None if v is None else str(v)


# --- SQLite ---------------------------------------------------------------------------------


def sqlite_online_backup(source: Path, dest: Path) -> None:
    """Copy a live SQLite database (WAL or not) consistently into a standalone file."""
    if not source.exists():
        raise InvalidInput(f"no SQLite database at {source}")
    tmp = dest.with_name(dest.name + ".tmp")
    tmp.unlink(missing_ok=True)
    src = sqlite3.connect(source, timeout=30)
    try:
        dst = sqlite3.connect(tmp)
        try:
            src.backup(dst)  # all pages in one step: one read snapshot of the source
            dst.execute("PRAGMA journal_mode=DELETE")
            check = dst.execute("PRAGMA integrity_check").fetchone()[0]
            if check != "ok":
                raise Unavailable(f"the backup of {source} fails its integrity check: {check}")
        finally:
            dst.close()
    finally:
        src.close()
    os.replace(tmp, dest)


def _sqlite_has_data(path: Path) -> bool:
    if not path.exists() or path.stat().st_size == 0:
        return False
    con = sqlite3.connect(path, timeout=30)
    try:
        tables = [r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type='table' AND name NOT LIKE 'sqlite_%' "
            "AND name NOT LIKE '%alembic_version'")]
        return any(con.execute(f'SELECT 1 FROM "{t}" LIMIT 1').fetchone() for t in tables)
    finally:
        con.close()


def sqlite_restore(backup_file: Path, target: Path) -> None:
    """Write a backup file into the database at ``target`` (replacing what it holds)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    src = sqlite3.connect(backup_file)
    try:
        dst = sqlite3.connect(target, timeout=30)
        try:
            src.backup(dst)
            check = dst.execute("PRAGMA integrity_check").fetchone()[0]
            if check != "ok":
                raise Unavailable(f"the restored {target} fails its integrity check: {check}")
        finally:
            dst.close()
    finally:
        src.close()


# --- the two stores -------------------------------------------------------------------------


@dataclass(frozen=True)
class _Part:
    """One database of the backup: the datastore or the registry."""

    name: str               # datastore | registry
    url: str
    schema: str | None
    version_table: str
    count_tables: Mapping[str, str]

    @property
    def backend(self) -> str:
        return _backend(self.url)

    def file_name(self) -> str:
        return f"{self.name}.sqlite" if self.backend == "sqlite" else f"{self.name}.pgdump"

    def pg_selection(self) -> list[str]:
        if self.name == "registry":
            return [f"--table={REGISTRY_TABLES}"]
        if self.schema:
            return [f"--schema={self.schema}"]
        return [f"--exclude-table={REGISTRY_TABLES}"]

    def dump(self, dest: Path) -> None:
        if self.backend == "sqlite":
            sqlite_online_backup(_sqlite_path(self.url), dest)
        else:
            _run([_pg_tool("pg_dump"), "--format=custom", "--no-owner", "--no-privileges",
                  f"--file={dest}", *self.pg_selection(), _libpq_url(self.url)])

    def has_data(self) -> bool:
        if self.backend == "sqlite":
            return _sqlite_has_data(_sqlite_path(self.url))
        return any(_counts(self.url, self.count_tables, self.schema).values())

    def load(self, src: Path) -> None:
        if self.backend == "sqlite":
            sqlite_restore(src, _sqlite_path(self.url))
        else:
            _run([_pg_tool("pg_restore"), "--clean", "--if-exists", "--no-owner",
                  "--no-privileges", "--single-transaction", f"--dbname={_libpq_url(self.url)}",
                  str(src)])


def _parts(locs: StoreLocations) -> list[_Part]:
    return [
        _Part("datastore", locs.datastore_url, locs.datastore_schema, "alembic_version",
              DATASTORE_TABLES),
        _Part("registry", locs.registry_url, None, "estimator_alembic_version",
              REGISTRY_COUNT_TABLES),
    ]


def _artifact_files(root: Path) -> list[Path]:
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_file() and not p.name.startswith("."))


def backup(locs: StoreLocations, dest: Path) -> dict[str, Any]:
    """Back up the datastore, the registry and its artifacts into ``dest``; the manifest.

    ``dest`` must be empty or new. Safe while the services run.
    """
    dest = dest.resolve()
    if dest.exists() and any(dest.iterdir()):
        raise Conflict(f"{dest} is not empty: back up into a new directory")
    dest.mkdir(parents=True, exist_ok=True)
    manifest: dict[str, Any] = {"version": BACKUP_VERSION,
                                "created_utc": datetime.now(UTC).isoformat(), "parts": {}}
    for part in _parts(locs):  # the registry before the artifacts (module doc)
        file = dest / part.file_name()
        part.dump(file)
        manifest["parts"][part.name] = {
            "backend": part.backend, "file": file.name, "sha256": sha256_file(file),
            "size_bytes": file.stat().st_size, "schema": part.schema,
            "revision": _revision_of_file(part, file),
            "rows": _counts_of_file(part, file),
        }
    art_dir = dest / ARTIFACTS_DIR_NAME
    art_dir.mkdir()
    files = {}
    for f in _artifact_files(locs.artifact_dir):
        digest = sha256_file(f)
        if f.stem != digest:
            raise Unavailable(f"artifact {f} does not hash to its name: the registry is corrupt")
        shutil.copy2(f, art_dir / f.name)
        files[f.name] = {"sha256": digest, "size_bytes": f.stat().st_size}
    manifest["artifacts"] = files
    tmp = dest / (MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, dest / MANIFEST_NAME)
    return manifest


def _revision_of_file(part: _Part, file: Path) -> str | None:
    # SQLite: read the copy (what was saved); PostgreSQL: the database at dump time.
    if part.backend == "sqlite":
        return _revision(f"sqlite:///{file}", part.version_table)
    return _revision(part.url, part.version_table, part.schema)


def _counts_of_file(part: _Part, file: Path) -> dict[str, int]:
    if part.backend == "sqlite":
        return _counts(f"sqlite:///{file}", part.count_tables)
    return _counts(part.url, part.count_tables, part.schema)


def read_manifest(src: Path) -> dict[str, Any]:
    try:
        manifest: dict[str, Any] = json.loads((src / MANIFEST_NAME).read_text())
    except FileNotFoundError:
        raise InvalidInput(f"{src} is not a backup: no {MANIFEST_NAME}") from None
    except ValueError as exc:
        raise InvalidInput(f"{src / MANIFEST_NAME} is not JSON: {exc}") from exc
    if manifest.get("version") != BACKUP_VERSION:
        raise InvalidInput(f"backup version {manifest.get('version')!r}, expected {BACKUP_VERSION}")
    return manifest


def verify(src: Path) -> dict[str, Any]:
    """The manifest, once every file of the backup matches its recorded sha256."""
    manifest = read_manifest(src)
    bad = []
    for name, part in manifest["parts"].items():
        f = src / part["file"]
        if not f.is_file() or sha256_file(f) != part["sha256"]:
            bad.append(f"{name} ({f.name})")
    for name, meta in manifest["artifacts"].items():
        f = src / ARTIFACTS_DIR_NAME / name
        if not f.is_file() or sha256_file(f) != meta["sha256"]:
            bad.append(f"artifact {name}")
    if bad:
        raise InvalidInput(f"the backup in {src} is damaged: {', '.join(bad)} "
                           "fail their checksums", damaged=bad)
    return manifest


def restore(src: Path, locs: StoreLocations, *, force: bool = False) -> dict[str, Any]:
    """Restore a backup into the store and registry at ``locs``; the manifest.

    Refuses (nothing written) when the backup is damaged, when its backends differ from the
    target's, or when a target already holds data and ``force`` is not set.
    """
    src = src.resolve()
    manifest = verify(src)
    parts = {p.name: p for p in _parts(locs)}
    for name, meta in manifest["parts"].items():
        if parts[name].backend != meta["backend"]:
            raise InvalidInput(f"the backup's {name} is {meta['backend']}, the target's "
                               f"{parts[name].backend}: restore into the same kind of database")
    if not force:
        full = [n for n, p in parts.items() if p.has_data()]
        if full:
            raise Conflict(f"the target {' and '.join(full)} already hold(s) data; restore into "
                           "an empty data directory, or pass --force to replace it", parts=full)
    for name, meta in manifest["parts"].items():
        parts[name].load(src / meta["file"])
    locs.artifact_dir.mkdir(parents=True, exist_ok=True)
    for name in manifest["artifacts"]:
        target = locs.artifact_dir / name
        if target.exists() and sha256_file(target) == manifest["artifacts"][name]["sha256"]:
            continue
        fd, tmp = tempfile.mkstemp(dir=locs.artifact_dir, prefix=".tmp-")
        os.close(fd)
        shutil.copyfile(src / ARTIFACTS_DIR_NAME / name, tmp)
        os.chmod(tmp, 0o444)  # artifacts are immutable (registry.ArtifactStore)
        os.replace(tmp, target)
    return manifest
