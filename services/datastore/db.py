"""Engines and migrations: SQLite (WAL, several processes) or PostgreSQL (psycopg 3) by URL.

SQLite: writes begin with ``BEGIN IMMEDIATE`` so that concurrent writers — threads or other
service processes on the same file — queue on the lock (``busy_timeout``) instead of failing
on a read-to-write upgrade; reads use a second engine with deferred transactions, which WAL
lets run beside a writer. PostgreSQL: one engine; writers of one run queue on its ``runs``
row (``SELECT … FOR UPDATE``), migrations on an advisory lock.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from sqlalchemy import event
from sqlalchemy.engine import Connection, Engine

from services.datastore.settings import DatastoreSettings

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
MIGRATION_LOCK_KEY = 0x7265_734D  # PostgreSQL advisory lock id ("resM") for migrations


def _sqlite_engine(url: sa.URL, settings: DatastoreSettings, begin_sql: str) -> Engine:
    if url.database and url.database != ":memory:":
        Path(url.database).parent.mkdir(parents=True, exist_ok=True)
    engine = sa.create_engine(
        url,
        connect_args={"check_same_thread": False,
                      "timeout": settings.sqlite_busy_timeout_ms / 1000.0},
        pool_size=settings.db_pool_size,
    )

    @event.listens_for(engine, "connect")
    def _connect(dbapi_connection: Any, _record: Any) -> None:
        # Let SQLAlchemy (below) issue BEGIN itself, not the sqlite3 module.
        dbapi_connection.isolation_level = None
        cur = dbapi_connection.cursor()
        cur.execute(f"PRAGMA busy_timeout = {int(settings.sqlite_busy_timeout_ms)}")
        cur.execute("PRAGMA journal_mode = WAL")
        cur.execute(f"PRAGMA synchronous = {settings.sqlite_synchronous}")
        cur.execute("PRAGMA foreign_keys = ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _begin(conn: Connection) -> None:
        conn.exec_driver_sql(begin_sql)

    return engine


class Database:
    """The datastore's engines. ``write()`` and ``read()`` give transactions."""

    def __init__(self, settings: DatastoreSettings, *, migrate: bool = True) -> None:
        self.settings = settings
        self.url = sa.make_url(settings.resolved_database_url())
        self.dialect = self.url.get_backend_name()
        if self.dialect == "sqlite":
            self.write_engine = _sqlite_engine(self.url, settings, "BEGIN IMMEDIATE")
            self.read_engine = _sqlite_engine(self.url, settings, "BEGIN")
        elif self.dialect == "postgresql":
            # No server-side prepared statements: a generic plan made while ``steps`` was
            # small (a fresh study) would keep scanning it sequentially as it grows.
            connect_args: dict[str, Any] = {"prepare_threshold": None}
            if settings.db_schema:
                connect_args["options"] = f"-csearch_path={settings.db_schema}"
            self.write_engine = sa.create_engine(
                self.url, connect_args=connect_args, pool_size=settings.db_pool_size,
                pool_pre_ping=True,
            )
            self.read_engine = self.write_engine
        else:
            raise ValueError(f"unsupported database {self.dialect!r}: use sqlite or postgresql")
        if migrate:
            self.upgrade()

    @property
    def is_sqlite(self) -> bool:
        return self.dialect == "sqlite"

    @contextmanager
    def write(self) -> Iterator[Connection]:
        """A write transaction (committed on success, rolled back on any error)."""
        with self.write_engine.begin() as conn:
            yield conn

    @contextmanager
    def read(self) -> Iterator[Connection]:
        """A read transaction: one consistent snapshot for everything read inside it."""
        with self.read_engine.begin() as conn:
            yield conn

    @contextmanager
    def locked_begin(self) -> Iterator[Connection]:
        """A write transaction that also holds the migration lock (one migrator at a time)."""
        with self.write() as conn:
            if not self.is_sqlite:  # SQLite's BEGIN IMMEDIATE already excludes other writers
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"),
                             {"k": MIGRATION_LOCK_KEY})
                if self.settings.db_schema:
                    conn.execute(sa.text(f'CREATE SCHEMA IF NOT EXISTS "{self.settings.db_schema}"'))
            yield conn

    def upgrade(self, revision: str = "head") -> None:
        """``alembic upgrade head`` on this database, safe with several starting processes."""
        cfg = alembic_config()
        with self.locked_begin() as conn:
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, revision)

    def current_revision(self) -> str | None:
        with self.read() as conn:
            try:
                return conn.execute(sa.text("SELECT version_num FROM alembic_version")).scalar()
            except sa.exc.DBAPIError:
                return None

    def ping(self) -> bool:
        try:
            with self.read() as conn:
                conn.execute(sa.text("SELECT 1"))
            return True
        except sa.exc.SQLAlchemyError:
            return False

    def dispose(self) -> None:
        self.write_engine.dispose()
        if self.read_engine is not self.write_engine:
            self.read_engine.dispose()


def alembic_config() -> Config:
    """Alembic configuration pointing at the packaged migrations (no ini file needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg
