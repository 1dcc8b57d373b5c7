"""Adapters from the typed HTTP clients in ``shared/clients`` to the controller's ports
(:mod:`services.controller.ports`); :class:`services.controller.app.ControllerPorts` wires
them from settings."""

from __future__ import annotations

import numpy as np

from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.errors import NotFound
from shared.schemas.datastore import Run, RunCreate, StepRecord
from shared.schemas.estimator import Prediction, PredictRequest
from shared.schemas.gateway import Forecast, Inputs, Measurement, Observation
from shared.schemas.twin import ResidualOracleRequest


class GatewayAdapter:
    """Gateway port over ``shared.clients.twin.TwinClient`` (same API on a real gateway)."""

    def __init__(self, client: TwinClient) -> None:
        self.client = client

    def measurements(self, simulation_id: str) -> Measurement:
        return self.client.measurements(simulation_id)

    def forecast(self, simulation_id: str, horizon: int) -> Forecast:
        return self.client.forecast(simulation_id, horizon)

    def observation(self, simulation_id: str, horizon: int) -> Observation:
        """Measurement and forecast in one request (NotFound from a gateway without it)."""
        return self.client.observation(simulation_id, horizon)

    def put_inputs(self, simulation_id: str, inputs: Inputs) -> object:
        return self.client.put_inputs(simulation_id, inputs)


class OracleAdapter:
    """ResidualOracle port over the twin's twin-only endpoint (never wired to a building)."""

    def __init__(self, client: TwinClient) -> None:
        self.client = client

    def residuals(self, simulation_id: str, step: int, q_heat_kw: np.ndarray,
                  q_cool_kw: np.ndarray) -> np.ndarray:
        answer = self.client.residual_oracle(simulation_id, ResidualOracleRequest(
            step=step, q_heat_kw=np.asarray(q_heat_kw, float).tolist(),
            q_cool_kw=np.asarray(q_cool_kw, float).tolist()))
        return np.asarray(answer.eps_k, float)


class EstimatorAdapter:
    def __init__(self, client: EstimatorClient) -> None:
        self.client = client

    def predict(self, request: PredictRequest) -> Prediction:
        return self.client.predict(request)


class RecorderAdapter:
    """Recorder port over ``shared.clients.datastore.DatastoreClient``."""

    def __init__(self, client: DatastoreClient) -> None:
        self.client = client

    def get_step(self, run_id: str, step: int) -> StepRecord | None:
        return self.client.get_step(run_id, step)

    def write_step(self, run_id: str, record: StepRecord) -> None:
        self.client.write_steps(run_id, [record])

    def get_run(self, run_id: str) -> Run | None:
        try:
            return self.client.get_run(run_id)
        except NotFound:
            return None

    def last_step(self, run_id: str) -> int | None:
        # the highest recorded step, past a gap of missed cycles (the contiguous last_step
        # would stay before the gap, and every later cycle would count the gap as missed)
        return self.client.run_status(run_id).latest_step

    def create_run(self, body: RunCreate) -> Run:
        return self.client.create_run(body)
