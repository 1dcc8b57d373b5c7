"""Fixtures of the controller's unit tests: the shipped building and one OCP pool per module."""

from __future__ import annotations

import pytest

from services.controller.solving import OcpPool
from shared.building import Building, load_building


@pytest.fixture(scope="module")
def building() -> Building:
    return load_building()


@pytest.fixture(scope="module")
def pool(building: Building) -> OcpPool:
    return OcpPool(building)
