"""Fixtures for the orchestrator's metric and report tests."""

from __future__ import annotations

from collections.abc import Callable

import pandas as pd
import pytest
from orchestrator_synthetic import make_run_frame

from shared.building import Building, load_building


@pytest.fixture(scope="session")
def building() -> Building:
    return load_building()


@pytest.fixture
def run_frame(building: Building) -> Callable[..., pd.DataFrame]:
    def make(**kwargs: object) -> pd.DataFrame:
        return make_run_frame(building, **kwargs)  # type: ignore[arg-type]

    return make
