"""Migrations match the tables and can run twice; the API token guards writes."""

from __future__ import annotations

from datetime import timedelta

import pytest
import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from fastapi.testclient import TestClient

from services.datastore import codec
from services.datastore.app import create_app
from services.datastore.db import Database, alembic_config
from services.datastore.settings import DatastoreSettings
from services.datastore.synthetic import synthetic_steps
from services.datastore.tables import metadata, runs, steps
from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError
from shared.schemas.datastore import Move, RunCreate


def test_head_schema_matches_tables_and_upgrade_is_idempotent(settings):
    db = Database(settings)
    try:
        head = ScriptDirectory.from_config(alembic_config()).get_current_head()
        assert db.current_revision() == head
        db.upgrade()  # again: nothing to do, no error
        assert db.current_revision() == head
        with db.read() as conn:
            diff = compare_metadata(MigrationContext.configure(conn), metadata)
        assert diff == []
    finally:
        db.dispose()


def test_auth_token_guards_writes(settings, tag):
    secured = settings.model_copy(update={"api_token": "s3cret"})
    body = RunCreate(run_id=f"{tag}-auth", scenario=tag, year=2022, dataset="d",
                     building_fingerprint="f", code_version="v")
    with TestClient(create_app(secured)) as tc:
        anonymous = DatastoreClient(http=tc)
        with pytest.raises(EmsError) as err:
            anonymous.create_run(body)
        assert err.value.code.value == "unauthorized"
        with pytest.raises(EmsError) as err:   # reads need a token too (issue 28)
            anonymous.list_runs(scenario=tag)
        assert err.value.code.value == "unauthorized"
        authorised = DatastoreClient(http=tc, token="s3cret")
        assert authorised.create_run(body).run_id == f"{tag}-auth"


def test_upgrade_to_0003_keeps_records_and_adds_next_move(tmp_path):
    """A store at revision 0002 with records upgrades in place: the records read back as
    before (no next move), and new records keep theirs."""
    settings = DatastoreSettings(data_dir=tmp_path, database_url=None, db_schema=None,
                                 api_token=None)
    db = Database(settings, migrate=False)
    try:
        db.upgrade("0002")
        recs = [r.model_copy(update={"eps_tilde_horizon": None})
                for r in synthetic_steps(3, seed=5)]
        run_id = "old-run"
        with db.write() as conn:
            conn.execute(sa.insert(runs).values(
                run_id=run_id, scenario="S0", year=2022, dataset="synthetic",
                building_fingerprint="abc", code_version="test", config={}, status="created",
                last_step=1, create_hash="0" * 64, created_utc_us=0, updated_utc_us=0))
            columns = {c["name"] for c in sa.inspect(conn).get_columns("steps")}
            assert "next_move" not in columns
            for rec in recs[:2]:
                row = codec.record_to_row(run_id, rec)
                conn.execute(sa.insert(steps).values(
                    {k: v for k, v in row.items() if k in columns}))
        db.upgrade("0003")
        assert db.current_revision() == "0003"
    finally:
        db.dispose()
    with TestClient(create_app(settings)) as http:
        client = DatastoreClient(http=http)
        assert client.get_step(run_id, 1) == recs[1]
        assert client.get_step(run_id, 1).next_move is None
        move = Move(q_heat_kw=[1.0] * 7, q_cool_kw=[-0.5] * 9, p_bat_kw=2.0, p_chp_kw=3.0,
                    q_rad_kw=4.0, p_grid_kw=5.0)
        new = recs[2].model_copy(update={"next_move": move})
        client.write_steps(run_id, [new])
        assert client.get_step(run_id, 2).next_move == move
        bad = new.model_copy(update={"step": 3, "time_utc": new.time_utc + timedelta(minutes=30),
                                     "next_move": move.model_copy(update={"p_chp_kw": 1e6})})
        with pytest.raises(EmsError) as exc:
            client.write_steps(run_id, [bad])
        assert "next_move.p_chp_kw" in str(exc.value)


def test_0004_adds_the_request_audit_table_and_downgrades(settings):
    """0003 → 0004 creates ``request_audit`` (runs kept), 0004 → 0003 drops it again; on
    SQLite and PostgreSQL (a schema of its own: the session's is at head already)."""
    if settings.db_schema:
        settings = settings.model_copy(update={"db_schema": settings.db_schema + "_m4"})
    db = Database(settings, migrate=False)
    try:
        db.upgrade("0003")
        with db.write() as conn:
            conn.execute(sa.insert(runs).values(
                run_id="kept", scenario="S0", year=2022, dataset="synthetic",
                building_fingerprint="abc", code_version="test", config={}, status="created",
                last_step=None, create_hash="0" * 64, created_utc_us=0, updated_utc_us=0))
        with db.read() as conn:
            assert "request_audit" not in sa.inspect(conn).get_table_names()
        db.upgrade("0004")
        with db.read() as conn:
            assert "request_audit" in sa.inspect(conn).get_table_names()
            assert conn.execute(sa.select(runs.c.run_id)).scalars().all() == ["kept"]
            indexes = {i["name"] for i in sa.inspect(conn).get_indexes("request_audit")}
        assert {"ix_request_audit_time", "ix_request_audit_resource"} <= indexes
        cfg = alembic_config()
        with db.locked_begin() as conn:
            cfg.attributes["connection"] = conn
            command.downgrade(cfg, "0003")
        with db.read() as conn:
            assert "request_audit" not in sa.inspect(conn).get_table_names()
        db.upgrade("0004")
        assert db.current_revision() == "0004"
    finally:
        if settings.db_schema:
            with db.write() as conn:
                conn.execute(sa.text(f'DROP SCHEMA IF EXISTS "{settings.db_schema}" CASCADE'))
        db.dispose()


def test_0005_adds_the_trend_table_and_downgrades(settings):
    """0004 → 0005 creates ``trend_samples`` with its key and its point + time index (the
    request audit kept), 0005 → 0004 drops it again; on SQLite and PostgreSQL."""
    if settings.db_schema:
        settings = settings.model_copy(update={"db_schema": settings.db_schema + "_m5"})
    db = Database(settings, migrate=False)
    try:
        db.upgrade("0004")
        with db.write() as conn:
            conn.execute(sa.text(
                "INSERT INTO request_audit (record_id, request_id, time_utc_us, service, "
                "principal, method, resource, resource_ids, status) VALUES ('r1', 'q1', 0, "
                "'twin', 'p', 'POST', '', '{}', 201)"))
        with db.read() as conn:
            assert "trend_samples" not in sa.inspect(conn).get_table_names()
        db.upgrade("0005")
        with db.read() as conn:
            insp = sa.inspect(conn)
            assert "trend_samples" in insp.get_table_names()
            assert insp.get_pk_constraint("trend_samples")["constrained_columns"] == [
                "gateway", "point", "time_utc_us"]
            indexes = {i["name"]: i["column_names"] for i in insp.get_indexes("trend_samples")}
            assert indexes["ix_trend_samples_point_time"] == ["point", "time_utc_us"]
            assert conn.execute(sa.text("SELECT record_id FROM request_audit")).scalars().all() \
                == ["r1"]
        cfg = alembic_config()
        with db.locked_begin() as conn:
            cfg.attributes["connection"] = conn
            command.downgrade(cfg, "0004")
        with db.read() as conn:
            assert "trend_samples" not in sa.inspect(conn).get_table_names()
        db.upgrade()
        assert db.current_revision() == "0006"
    finally:
        if settings.db_schema:
            with db.write() as conn:
                conn.execute(sa.text(f'DROP SCHEMA IF EXISTS "{settings.db_schema}" CASCADE'))
        db.dispose()
