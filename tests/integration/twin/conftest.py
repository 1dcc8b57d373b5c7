from __future__ import annotations

from pathlib import Path

import pytest

from services.twin.fmu_model import AssembledFmu, assemble_fmu
from shared.building import Building


@pytest.fixture(scope="session")
def twin_fmu(building: Building, tmp_path_factory: pytest.TempPathFactory) -> AssembledFmu:
    return assemble_fmu(building, tmp_path_factory.mktemp("fmu-cache"))


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("datasets")
