"""One data directory with the synthetic years the boundary tests share (built once)."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.boundary.store import load_year
from shared.building import Building, load_building

SEED = 42


@pytest.fixture(scope="session")
def building() -> Building:
    return load_building()


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("boundary-data")


@pytest.fixture(scope="session")
def year_2023(data_dir: Path, building: Building):
    return load_year(f"synthetic-seed{SEED}", 2023, data_dir, building=building)


@pytest.fixture(scope="session")
def year_2022(data_dir: Path, building: Building):
    return load_year(f"synthetic-seed{SEED}", 2022, data_dir, building=building)
