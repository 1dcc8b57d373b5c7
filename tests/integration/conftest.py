"""Fixtures of the integration tests that run a service's app in-process."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from services.datastore.app import create_app
from services.datastore.settings import DatastoreSettings
from shared.building import Building, load_building
from shared.clients.datastore import DatastoreClient


@pytest.fixture(scope="session")
def building() -> Building:
    """The shipped building (frozen; a test module that needs another defines its own)."""
    return load_building()


@pytest.fixture
def datastore(tmp_path: Path) -> Iterator[DatastoreClient]:
    """A client of a fresh datastore app (SQLite in ``tmp_path``, no token), in-process."""
    settings = DatastoreSettings(data_dir=tmp_path, database_url=None, api_token=None)
    with TestClient(create_app(settings)) as tc:
        yield DatastoreClient(http=tc)
