"""Gateway fixtures."""

from __future__ import annotations

import pytest

from shared.building import Building, load_building


@pytest.fixture(scope="session")
def building() -> Building:
    return load_building()
