"""The model registry (DESIGN §5; STYLE.md registry rules, after mlflow's model registry).

Metadata in SQL (SQLAlchemy 2; an SQLite file in ``data_dir`` by default), artifacts on disk,
content-addressed by their sha256. Rules:

* versions are keyed by (name, version), numbered monotonically per name, and immutable —
  the lineage row is written once and never updated;
* aliases point at versions; promoting or rolling back moves an alias, and every move is
  kept as an event;
* deletes are soft (a version is marked deleted, its row and artifacts stay);
* an artifact is only trusted when its bytes hash to the sha256 recorded in the lineage;
* a training with an idempotency key makes at most one version: the key's row
  (``estimator_trainings``) is first the claim of the attempt that trains it, then the version
  it registered, written in the same transaction as the version.

The schema is under Alembic (``services/estimator/migrations``, version table
``estimator_alembic_version``): :func:`upgrade` runs at start, one migrator at a time, and
adopts a registry made before the migrations existed (tables, no version table).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import tempfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy import (
    DateTime,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    create_engine,
    event,
    func,
    inspect,
    select,
    text,
    update,
)
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

from shared.errors import Conflict, CorruptArtifact, InvalidInput, NotFound
from shared.schemas.estimator import Alias, ArtifactRef, ModelSummary, ModelVersion

_VERSION_RETRIES = 20  # concurrent trainers racing for the next number
MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
VERSION_TABLE = "estimator_alembic_version"
BASELINE_REVISION = "0001"  # the schema `Base.metadata.create_all` made before Alembic
MIGRATION_LOCK_KEY = 0x7265_734E  # PostgreSQL advisory lock id (the datastore's is ...4D)


class Base(DeclarativeBase):
    pass


class ModelRow(Base):
    __tablename__ = "estimator_models"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    created_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class VersionRow(Base):
    __tablename__ = "estimator_versions"
    __table_args__ = (UniqueConstraint("name", "version", name="uq_estimator_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(ForeignKey("estimator_models.name"), index=True)
    version: Mapped[int] = mapped_column(Integer)
    created_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    lineage_json: Mapped[str] = mapped_column(Text)
    deleted_utc: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class AliasRow(Base):
    __tablename__ = "estimator_aliases"

    name: Mapped[str] = mapped_column(ForeignKey("estimator_models.name"), primary_key=True)
    alias: Mapped[str] = mapped_column(String(64), primary_key=True)
    version: Mapped[int] = mapped_column(Integer)
    updated_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class AliasEventRow(Base):
    __tablename__ = "estimator_alias_events"
    __table_args__ = (Index("ix_estimator_alias_events_name_alias", "name", "alias", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64))
    alias: Mapped[str] = mapped_column(String(64))
    from_version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    to_version: Mapped[int] = mapped_column(Integer)
    at_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class TrainingRow(Base):
    """A training's idempotency key: the attempt that claims it, then the version it made."""

    __tablename__ = "estimator_trainings"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    idempotency_key: Mapped[str] = mapped_column(String(255), primary_key=True)
    request_sha256: Mapped[str] = mapped_column(String(64))
    version: Mapped[int | None] = mapped_column(Integer, nullable=True)
    owner: Mapped[str] = mapped_column(String(128))
    created_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    heartbeat_utc: Mapped[datetime] = mapped_column(DateTime(timezone=True))


@dataclass(frozen=True)
class TrainingClaim:
    """What :meth:`Registry.claim_training` found: the key is this attempt's to train
    (``mine``), or it made ``version`` already, or another attempt (``owner``) trains it."""

    mine: bool
    version: int | None
    owner: str


def _utc(t: datetime) -> datetime:
    """SQLite returns naive datetimes; everything stored is UTC."""
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record):
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        return engine
    return create_engine(url, pool_pre_ping=True)


def alembic_config() -> Config:
    """Alembic configuration pointing at the packaged migrations (no ini file needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


@contextlib.contextmanager
def _migration_lock(engine: Engine) -> Iterator[None]:
    """One migrator at a time: several estimator processes may start on one registry."""
    url = engine.url
    if url.get_backend_name() == "sqlite":
        if not url.database or url.database == ":memory:":
            yield  # a private in-memory database has no other migrator
            return
        with open(f"{url.database}.migrate.lock", "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)
        return
    yield  # PostgreSQL: the advisory lock taken inside the transaction (migration_connection)


@contextlib.contextmanager
def migration_connection(engine: Engine) -> Iterator[Connection]:
    """A transaction holding the migration lock, for alembic to run on."""
    with _migration_lock(engine), engine.begin() as conn:
        if engine.url.get_backend_name() == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK_KEY})
        yield conn


def _is_pre_alembic(conn: Connection) -> bool:
    tables = set(inspect(conn).get_table_names())
    return VERSION_TABLE not in tables and ModelRow.__tablename__ in tables


def upgrade(engine: Engine, revision: str = "head") -> None:
    """``alembic upgrade`` on the registry's database.

    A registry created before the migrations (today's tables, no version table) is stamped at
    the baseline revision first — its schema is exactly that revision's — so its rows stay and
    only the later migrations run on it.
    """
    cfg = alembic_config()
    with migration_connection(engine) as conn:
        cfg.attributes["connection"] = conn
        if _is_pre_alembic(conn):
            command.stamp(cfg, BASELINE_REVISION)
        command.upgrade(cfg, revision)


def current_revision(engine: Engine) -> str | None:
    """The revision the registry's schema is at (None: not under Alembic)."""
    with engine.connect() as conn:
        if VERSION_TABLE not in inspect(conn).get_table_names():
            return None
        row: Any = conn.execute(text(f"SELECT version_num FROM {VERSION_TABLE}")).scalar()
        return None if row is None else str(row)


class ArtifactStore:
    """Artifacts on disk, content-addressed: ``<root>/<sha256>.<ext>``, written atomically."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, file: str) -> Path:
        p = (self.root / file).resolve()
        if p.parent != self.root.resolve():
            raise CorruptArtifact(f"artifact file name {file!r} leaves the artifact directory")
        return p

    def put(self, data: bytes, fmt: str) -> ArtifactRef:
        digest = hashlib.sha256(data).hexdigest()
        ext = "json" if fmt == "xgboost-json" else "npz"
        file = f"{digest}.{ext}"
        target = self.path(file)
        if not target.exists():
            fd, tmp = tempfile.mkstemp(dir=self.root, prefix=".tmp-")
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.chmod(tmp, 0o444)  # artifacts are immutable
                os.replace(tmp, target)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
        return ArtifactRef(file=file, format=fmt, sha256=digest, size_bytes=len(data))

    def get(self, ref: ArtifactRef) -> bytes:
        """The artifact's bytes, only if they hash to the recorded sha256."""
        try:
            data = self.path(ref.file).read_bytes()
        except OSError as exc:
            raise CorruptArtifact(f"artifact {ref.file} is missing or unreadable: {exc}") from exc
        digest = hashlib.sha256(data).hexdigest()
        if digest != ref.sha256:
            raise CorruptArtifact(
                f"artifact {ref.file} fails its sha256 check (recorded {ref.sha256[:12]}…, "
                f"found {digest[:12]}…): it was corrupted or tampered with",
                file=ref.file,
            )
        return data


class Registry:
    """Versions, aliases and lineage in SQL."""

    def __init__(self, engine: Engine, *, migrate: bool = True) -> None:
        self.engine = engine
        self._session = sessionmaker(engine, expire_on_commit=False)
        self._lock = threading.Lock()
        if migrate:
            upgrade(engine)

    def ping(self) -> bool:
        with self._session() as s:
            s.execute(select(1))
        return True

    # ---------------------------------------------------------------------------- versions

    def create_version(self, draft: ModelVersion) -> ModelVersion:
        """Store ``draft`` under the next version number of its name (see :meth:`register`)."""
        return self.register(draft)[0]

    def register(self, draft: ModelVersion, *,
                 idempotency_key: str | None = None) -> tuple[ModelVersion, bool]:
        """Store ``draft`` under the next version number of its name (its ``version`` is
        replaced). Safe against concurrent trainers: the (name, version) unique constraint
        decides, a loser retries with the next number.

        With ``idempotency_key`` (claimed before, :meth:`claim_training`) the key's row takes
        the version in the same transaction, and only if no attempt registered one for it
        yet; else nothing is stored and the version registered first is answered. Returns the
        version and whether this call stored it.
        """
        now = datetime.now(UTC)
        with self._lock:
            for _ in range(_VERSION_RETRIES):
                with self._session() as s:
                    try:
                        if s.get(ModelRow, draft.name) is None:
                            s.add(ModelRow(name=draft.name, created_utc=now))
                            s.flush()
                        latest = s.scalar(select(func.max(VersionRow.version))
                                          .where(VersionRow.name == draft.name))
                        mv = draft.model_copy(update={"version": (latest or 0) + 1,
                                                      "created_utc": now})
                        if idempotency_key is not None and not self._take_version(
                                s, draft.name, idempotency_key, mv.version):
                            s.rollback()
                            return self._keyed_version(draft.name, idempotency_key), False
                        s.add(VersionRow(name=mv.name, version=mv.version, created_utc=now,
                                         lineage_json=mv.model_dump_json()))
                        s.commit()
                        return mv, True
                    except IntegrityError:
                        s.rollback()
            raise Conflict(f"could not allocate a version for model {draft.name!r}; retry")

    @staticmethod
    def _take_version(s: Session, name: str, key: str, version: int) -> bool:
        """Write ``version`` into the key's row unless it holds one (a conditional UPDATE: two
        attempts that both trained serialize on the row, the second finds it taken)."""
        done = s.execute(update(TrainingRow).where(
            TrainingRow.name == name, TrainingRow.idempotency_key == key,
            TrainingRow.version.is_(None)).values(version=version))
        return done.rowcount == 1  # type: ignore[attr-defined]

    def _keyed_version(self, name: str, key: str) -> ModelVersion:
        with self._session() as s:
            row = s.get(TrainingRow, (name, key))
            if row is None or row.version is None:
                raise Conflict(f"the training with Idempotency-Key {key!r} of model {name!r} "
                               "lost its claim before it registered; retry")
            return self._to_model(self._row(s, name, row.version))

    # ------------------------------------------------------------------- idempotency keys

    def claim_training(self, name: str, key: str, request_sha256: str, owner: str, *,
                       stale_after_s: float) -> TrainingClaim:
        """Claim ``key`` of model ``name`` for the training attempt ``owner``.

        A new key is claimed (``mine``). A key seen before with another request body is the
        caller's mistake (422). A key whose training registered a version answers it; one
        still being trained answers its owner — unless that owner's heartbeat is older than
        ``stale_after_s`` (its process died), then the claim passes to ``owner``.
        """
        for _ in range(_VERSION_RETRIES):
            now = datetime.now(UTC)
            with self._session() as s:
                row = s.get(TrainingRow, (name, key))
                if row is None:
                    s.add(TrainingRow(name=name, idempotency_key=key,
                                      request_sha256=request_sha256, version=None, owner=owner,
                                      created_utc=now, heartbeat_utc=now))
                    try:
                        s.commit()
                    except IntegrityError:  # another attempt claimed it meanwhile
                        s.rollback()
                        continue
                    return TrainingClaim(True, None, owner)
                if row.request_sha256 != request_sha256:
                    raise InvalidInput(
                        f"Idempotency-Key {key!r} of model {name!r} was sent before with "
                        "another request body: a key names one training; use a new key for "
                        "another", field="Idempotency-Key")
                if row.version is not None:
                    return TrainingClaim(False, row.version, row.owner)
                if now - _utc(row.heartbeat_utc) <= timedelta(seconds=stale_after_s):
                    return TrainingClaim(False, None, row.owner)
                taken = s.execute(update(TrainingRow).where(
                    TrainingRow.name == name, TrainingRow.idempotency_key == key,
                    TrainingRow.owner == row.owner, TrainingRow.version.is_(None),
                    TrainingRow.heartbeat_utc == row.heartbeat_utc,
                ).values(owner=owner, heartbeat_utc=now))
                s.commit()
                if taken.rowcount == 1:  # type: ignore[attr-defined]
                    return TrainingClaim(True, None, owner)
        raise Conflict(f"could not claim Idempotency-Key {key!r} of model {name!r}; retry")

    def heartbeat_training(self, name: str, key: str, owner: str) -> bool:
        """Keep ``owner``'s claim alive; False: the claim is no longer its own."""
        with self._session() as s:
            done = s.execute(update(TrainingRow).where(
                TrainingRow.name == name, TrainingRow.idempotency_key == key,
                TrainingRow.owner == owner, TrainingRow.version.is_(None),
            ).values(heartbeat_utc=datetime.now(UTC)))
            s.commit()
            return done.rowcount == 1  # type: ignore[attr-defined]

    def release_training(self, name: str, key: str, owner: str) -> None:
        """Drop ``owner``'s claim of a training that failed, so a repeat trains again."""
        with self._session() as s:
            row = s.get(TrainingRow, (name, key))
            if row is not None and row.owner == owner and row.version is None:
                s.delete(row)
                s.commit()

    def _row(self, s: Session, name: str, version: int) -> VersionRow:
        row = s.scalar(select(VersionRow).where(VersionRow.name == name,
                                                VersionRow.version == version))
        if row is None:
            raise NotFound(f"model {name!r} has no version {version}")
        return row

    @staticmethod
    def _to_model(row: VersionRow) -> ModelVersion:
        mv = ModelVersion.model_validate_json(row.lineage_json)
        return mv.model_copy(update={"deleted": row.deleted_utc is not None})

    def get_version(self, name: str, version: int, *, allow_deleted: bool = True) -> ModelVersion:
        with self._session() as s:
            row = self._row(s, name, version)
            if row.deleted_utc is not None and not allow_deleted:
                raise NotFound(f"version {version} of model {name!r} was deleted")
            return self._to_model(row)

    def list_versions(self, name: str, *, include_deleted: bool = False) -> list[ModelVersion]:
        with self._session() as s:
            if s.get(ModelRow, name) is None:
                raise NotFound(f"no model named {name!r}")
            q = select(VersionRow).where(VersionRow.name == name).order_by(VersionRow.version)
            if not include_deleted:
                q = q.where(VersionRow.deleted_utc.is_(None))
            return [self._to_model(r) for r in s.scalars(q)]

    def delete_version(self, name: str, version: int) -> ModelVersion:
        """Soft delete; refused while an alias points at the version."""
        with self._lock, self._session() as s:
            row = self._row(s, name, version)
            pointing = s.scalars(select(AliasRow.alias).where(AliasRow.name == name,
                                                              AliasRow.version == version)).all()
            if pointing:
                raise Conflict(f"aliases {sorted(pointing)} point at version {version}; "
                               "move them first", aliases=sorted(pointing))
            if row.deleted_utc is None:
                row.deleted_utc = datetime.now(UTC)
                s.commit()
            return self._to_model(row)

    def list_models(self) -> list[ModelSummary]:
        with self._session() as s:
            names = s.scalars(select(ModelRow.name).order_by(ModelRow.name)).all()
            out = []
            for name in names:
                live = select(VersionRow.version).where(VersionRow.name == name,
                                                        VersionRow.deleted_utc.is_(None))
                versions = s.scalars(live).all()
                aliases = {a.alias: a.version for a in
                           s.scalars(select(AliasRow).where(AliasRow.name == name))}
                out.append(ModelSummary(name=name, latest_version=max(versions, default=None),
                                        n_versions=len(versions), aliases=aliases))
            return out

    # ----------------------------------------------------------------------------- aliases

    def set_alias(self, name: str, alias: str, version: int) -> Alias:
        now = datetime.now(UTC)
        with self._lock, self._session() as s:
            row = self._row(s, name, version)
            if row.deleted_utc is not None:
                raise Conflict(f"version {version} of model {name!r} was deleted")
            current = s.get(AliasRow, (name, alias))
            previous = None if current is None else current.version
            if current is None:
                current = AliasRow(name=name, alias=alias, version=version, updated_utc=now)
                s.add(current)
            elif current.version != version:
                current.version = version
                current.updated_utc = now
            else:  # idempotent: same target, nothing moves
                return Alias(name=name, alias=alias, version=version,
                             updated_utc=_utc(current.updated_utc),
                             previous_version=self._previous(s, name, alias, version))
            s.add(AliasEventRow(name=name, alias=alias, from_version=previous,
                                to_version=version, at_utc=now))
            s.commit()
            return Alias(name=name, alias=alias, version=version, updated_utc=now,
                         previous_version=previous)

    @staticmethod
    def _previous(s: Session, name: str, alias: str, version: int) -> int | None:
        ev = s.scalar(select(AliasEventRow).where(
            AliasEventRow.name == name, AliasEventRow.alias == alias,
            AliasEventRow.to_version == version).order_by(AliasEventRow.id.desc()))
        return None if ev is None else ev.from_version

    def get_alias(self, name: str, alias: str) -> Alias:
        with self._session() as s:
            row = s.get(AliasRow, (name, alias))
            if row is None:
                raise NotFound(f"model {name!r} has no alias {alias!r}")
            return Alias(name=name, alias=alias, version=row.version,
                         updated_utc=_utc(row.updated_utc),
                         previous_version=self._previous(s, name, alias, row.version))

    def alias_version(self, name: str, alias: str) -> int:
        """The version an alias points at (one light query; the predict path)."""
        with self.engine.connect() as conn:
            v = conn.execute(select(AliasRow.version).where(AliasRow.name == name,
                                                            AliasRow.alias == alias)).scalar()
        if v is None:
            raise NotFound(f"model {name!r} has no alias {alias!r}")
        return int(v)

    def alias_history(self, name: str, alias: str) -> list[int]:
        """Versions the alias has pointed at, newest first, each once (for fallbacks)."""
        with self._session() as s:
            evs = s.scalars(select(AliasEventRow.to_version).where(
                AliasEventRow.name == name, AliasEventRow.alias == alias)
                .order_by(AliasEventRow.id.desc())).all()
        seen: list[int] = []
        for v in evs:
            if v not in seen:
                seen.append(v)
        return seen
