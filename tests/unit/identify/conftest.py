"""Fixtures of the identification tests: the shipped building and a perturbed 'true' one."""

from __future__ import annotations

import numpy as np
import pytest

from services.orchestrator.run.identify import parameters_of, with_parameters
from shared.building import Building, load_building

TRUTH_SEED = 3
TRUTH_RANGE = (0.7, 1.4)
"""The true parameters are the nominal ones times a seeded factor in this range."""


@pytest.fixture(scope="session")
def building() -> Building:
    return load_building()


@pytest.fixture(scope="session")
def truth(building: Building) -> tuple[Building, np.ndarray]:
    params = parameters_of(building)
    nominal = np.array([p.nominal for p in params])
    factors = np.random.default_rng(TRUTH_SEED).uniform(*TRUTH_RANGE, len(params))
    values = nominal * factors
    return with_parameters(building, params, values), values
