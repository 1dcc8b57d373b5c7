"""Datastore fixtures: every test runs against an SQLite file and against PostgreSQL.

PostgreSQL tests use one fresh schema per test session (dropped at the end), so other users
of the server and parallel sessions are not disturbed; they skip if the server is away.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator
from typing import Any

import psycopg
import pytest
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from services.datastore.settings import DatastoreSettings
from shared.clients.datastore import DatastoreClient
from shared.schemas.datastore import RunCreate

PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
PG_DSN = "postgresql://postgres@127.0.0.1:5432/test"


@pytest.fixture(scope="session")
def pg_schema() -> Iterator[str]:
    try:
        conn = psycopg.connect(PG_DSN, connect_timeout=3, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL unreachable at {PG_DSN}: {exc}")
    schema = f"ems_test_{uuid.uuid4().hex[:12]}"
    try:
        yield schema
    finally:
        conn.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
        conn.close()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def engine_name(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def settings(engine_name: str, request: pytest.FixtureRequest, tmp_path) -> DatastoreSettings:
    if engine_name == "sqlite":
        return DatastoreSettings(data_dir=tmp_path, database_url=None, db_schema=None,
                                 api_token=None)
    schema = request.getfixturevalue("pg_schema")
    return DatastoreSettings(data_dir=tmp_path, database_url=PG_URL, db_schema=schema,
                             api_token=None)


@pytest.fixture
def http(settings: DatastoreSettings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as tc:
        yield tc


@pytest.fixture
def client(http: TestClient) -> DatastoreClient:
    return DatastoreClient(http=http)


@pytest.fixture
def tag() -> str:
    """A per-test unique scenario name (runs of other tests share the PostgreSQL schema)."""
    return "t" + uuid.uuid4().hex[:10]


@pytest.fixture
def make_run(client: DatastoreClient, tag: str) -> Callable[..., str]:
    """Create a run of this test's scenario; returns its id."""

    def make(year: int = 2022, **kw: Any) -> str:
        body = RunCreate(run_id=f"{tag}-{uuid.uuid4().hex[:8]}", scenario=tag, year=year,
                         dataset="synthetic", building_fingerprint="abc", code_version="test",
                         **kw)
        return client.create_run(body).run_id

    return make
