"""The model registry's schema under Alembic: head matches the ORM, today's registries upgrade.

"Today's schema" is the one ``Base.metadata.create_all`` made before the migrations existed
(commit dc91646); ``LEGACY`` below is a frozen copy of those table definitions, so the test
keeps creating exactly that schema whatever the ORM becomes. Runs on SQLite and, when the
server is there, on PostgreSQL (a throw-away schema).
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import psycopg
import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Engine

from services.estimator import registry as reg
from shared.schemas.estimator import ModelVersion, Selection

PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
PG_DSN = "postgresql://postgres@127.0.0.1:5432/test"

LEGACY = sa.MetaData()
sa.Table("estimator_models", LEGACY,
         sa.Column("name", sa.String(64), primary_key=True),
         sa.Column("created_utc", sa.DateTime(timezone=True), nullable=False))
sa.Table("estimator_versions", LEGACY,
         sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
         sa.Column("name", sa.String(64), sa.ForeignKey("estimator_models.name"),
                   nullable=False, index=True),
         sa.Column("version", sa.Integer, nullable=False),
         sa.Column("created_utc", sa.DateTime(timezone=True), nullable=False),
         sa.Column("lineage_json", sa.Text, nullable=False),
         sa.Column("deleted_utc", sa.DateTime(timezone=True), nullable=True),
         sa.UniqueConstraint("name", "version", name="uq_estimator_version"))
sa.Table("estimator_aliases", LEGACY,
         sa.Column("name", sa.String(64), sa.ForeignKey("estimator_models.name"),
                   primary_key=True),
         sa.Column("alias", sa.String(64), primary_key=True),
         sa.Column("version", sa.Integer, nullable=False),
         sa.Column("updated_utc", sa.DateTime(timezone=True), nullable=False))
sa.Table("estimator_alias_events", LEGACY,
         sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
         sa.Column("name", sa.String(64), nullable=False, index=True),
         sa.Column("alias", sa.String(64), nullable=False),
         sa.Column("from_version", sa.Integer, nullable=True),
         sa.Column("to_version", sa.Integer, nullable=False),
         sa.Column("at_utc", sa.DateTime(timezone=True), nullable=False))

HEAD = ScriptDirectory.from_config(reg.alembic_config()).get_current_head()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def engine(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Engine]:
    if request.param == "sqlite":
        eng = reg.make_engine(f"sqlite:///{tmp_path / 'registry.sqlite'}")
        yield eng
        eng.dispose()
        return
    try:
        admin = psycopg.connect(PG_DSN, connect_timeout=3, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL unreachable at {PG_DSN}: {exc}")
    schema = f"ems_reg_{uuid.uuid4().hex[:12]}"
    admin.execute(f'CREATE SCHEMA "{schema}"')
    eng = reg.make_engine(f"{PG_URL}?options=-csearch_path%3D{schema}")
    try:
        yield eng
    finally:
        eng.dispose()
        admin.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
        admin.close()


def _draft(name: str, seed: int) -> ModelVersion:
    t0 = datetime(2023, 1, 1, tzinfo=UTC)
    return ModelVersion(
        name=name, version=0, created_utc=t0, code_version="0.1.0", building_fingerprint="fp",
        zone_names=["z1", "z2"], selections=[Selection(run_id="S0-2022")],
        resolved_selections=[Selection(run_id="S0-2022", start_utc=t0, end_utc=t0)],
        holdout_fraction=0.2, refit_full=False, seed=seed, n_rows=100, n_train=80,
        n_holdout=20, rows_per_run={"S0-2022": 100}, data_start_utc=t0, data_end_utc=t0,
        data_fingerprint_sha256=f"{seed:064x}", groups=[], note=f"seed {seed}",
    )


def _schema_diff(engine: Engine) -> list:
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"version_table": reg.VERSION_TABLE})
        return compare_metadata(ctx, reg.Base.metadata)


def test_a_new_registry_is_at_head_and_matches_the_orm(engine: Engine) -> None:
    reg.Registry(engine)
    assert reg.current_revision(engine) == HEAD == "0003"
    assert _schema_diff(engine) == []
    reg.Registry(engine)  # a second start migrates nothing and fails nothing
    assert reg.current_revision(engine) == HEAD


def test_todays_registry_upgrades_with_its_data(engine: Engine) -> None:
    LEGACY.create_all(engine)
    old = reg.Registry(engine, migrate=False)  # today's rows, written into today's schema
    v1 = old.create_version(_draft("residual", 1))
    v2 = old.create_version(_draft("residual", 2))
    v3 = old.create_version(_draft("residual", 3))
    old.set_alias("residual", "champion", 1)
    old.set_alias("residual", "champion", 2)
    old.delete_version("residual", 3)
    other = old.create_version(_draft("other", 9))
    assert reg.current_revision(engine) is None
    assert _schema_diff(engine) != []  # the old index: there is something to migrate

    new = reg.Registry(engine)  # what the estimator does at start

    assert reg.current_revision(engine) == HEAD
    assert _schema_diff(engine) == []
    with engine.connect() as conn:
        indexes = {ix["name"] for ix in sa.inspect(conn).get_indexes("estimator_alias_events")}
    assert indexes == {"ix_estimator_alias_events_name_alias"}
    # every row is there and reads back as it was written
    assert new.get_version("residual", 1) == v1
    assert new.get_version("residual", 2) == v2
    assert new.get_version("residual", 3) == v3.model_copy(update={"deleted": True})
    assert [v.version for v in new.list_versions("residual")] == [1, 2]
    assert new.get_version("other", 1) == other
    alias = new.get_alias("residual", "champion")
    assert (alias.version, alias.previous_version) == (2, 1)
    assert new.alias_history("residual", "champion") == [2, 1]
    # numbering carries on after the upgrade
    assert new.create_version(_draft("residual", 4)).version == 4
    reg.Registry(engine)
    assert reg.current_revision(engine) == HEAD


def test_the_version_table_is_the_registrys_own(engine: Engine) -> None:
    """A datastore's ``alembic_version`` in the same database does not confuse the registry."""
    with engine.begin() as conn:
        conn.execute(sa.text("CREATE TABLE alembic_version (version_num VARCHAR(32) NOT NULL)"))
        conn.execute(sa.text("INSERT INTO alembic_version VALUES ('0001')"))
    reg.Registry(engine)
    assert reg.current_revision(engine) == HEAD
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT version_num FROM alembic_version")).scalar() == "0001"
