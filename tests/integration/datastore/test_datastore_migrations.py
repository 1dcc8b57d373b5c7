"""Migrations match the tables and can run twice; the API token guards writes."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from services.datastore.db import Database, alembic_config
from services.datastore.tables import metadata
from shared.clients.datastore import DatastoreClient
from shared.errors import EmsError
from shared.schemas.datastore import RunCreate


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
        assert anonymous.list_runs(scenario=tag) == []  # reads need no token
        authorised = DatastoreClient(http=tc, token="s3cret")
        assert authorised.create_run(body).run_id == f"{tag}-auth"
