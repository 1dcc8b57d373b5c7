"""What the control cycle depends on, as small Protocols (STYLE.md: ports with fakes).

Real adapters over the typed HTTP clients live in :mod:`services.controller.adapters`; in-memory
fakes for tests in :mod:`services.controller.fakes`.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from shared.schemas.datastore import Run, StepRecord
from shared.schemas.estimator import Prediction, PredictRequest
from shared.schemas.gateway import Forecast, Inputs, Measurement


class Gateway(Protocol):
    """The building gateway API (a twin or a real building), DESIGN §7."""

    def measurements(self, simulation_id: str) -> Measurement:
        """The latest measurement (step k)."""
        ...

    def forecast(self, simulation_id: str, horizon: int) -> Forecast:
        """Boundary signals for k..k+horizon−1."""
        ...

    def put_inputs(self, simulation_id: str, inputs: Inputs) -> object:
        """Write the set-points for step ``inputs.step``."""
        ...


class ResidualOracle(Protocol):
    """Twin only: the true residual ε(n|k) along a plan (a real building has none)."""

    def residuals(self, simulation_id: str, step: int, q_heat_kw: np.ndarray,
                  q_cool_kw: np.ndarray) -> np.ndarray:
        """ε(n|k) (N, zones) [K] for heating (N, building zones) and cooling (N, zones) [kW]
        from step k (the simulation's current step); raises shared.errors on failure."""
        ...


class Estimator(Protocol):
    def predict(self, request: PredictRequest) -> Prediction:
        """ε̃(n|k) for the feature rows of ``request``; raises shared.errors on failure."""
        ...


class Recorder(Protocol):
    """The datastore as the cycle sees it."""

    def get_step(self, run_id: str, step: int) -> StepRecord | None:
        """The record of step k, None if not recorded (unknown run: NotFound)."""
        ...

    def write_step(self, run_id: str, record: StepRecord) -> None:
        """Store a record; same content again is a no-op, different content a Conflict."""
        ...

    def get_run(self, run_id: str) -> Run | None:
        """The run (None if unknown)."""
        ...

    def last_step(self, run_id: str) -> int | None:
        """The highest recorded step of a run (past any missing steps), None if none."""
        ...
