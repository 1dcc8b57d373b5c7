"""Adapters from the typed HTTP clients in ``shared/clients`` to the controller's ports.

Client modules are imported lazily (in :func:`build_adapters`), so the controller starts even
where a client is not installed; the missing piece then shows in ``/ready``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from shared.errors import NotFound
from shared.schemas.datastore import Run, RunCreate, StepRecord
from shared.schemas.estimator import Prediction, PredictRequest
from shared.schemas.gateway import Forecast, Inputs, Measurement, Observation


class GatewayAdapter:
    """Gateway port over ``shared.clients.twin.TwinClient`` (same API on a real gateway)."""

    def __init__(self, client: Any) -> None:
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


class EstimatorAdapter:
    def __init__(self, client: Any) -> None:
        self.client = client

    def predict(self, request: PredictRequest) -> Prediction:
        return self.client.predict(request)


class RecorderAdapter:
    """Recorder port over ``shared.clients.datastore.DatastoreClient``."""

    def __init__(self, client: Any) -> None:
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
        return self.client.run_status(run_id).last_step

    def create_run(self, body: RunCreate) -> Run:
        return self.client.create_run(body)


@dataclass
class Adapters:
    gateway: GatewayAdapter | None
    estimator: EstimatorAdapter | None
    recorder: RecorderAdapter | None
    clients: list[Any]
    missing: dict[str, str]


def build_adapters(settings: Any) -> Adapters:
    """Wire the real clients from settings; a client module that does not import is reported."""
    token, timeout = settings.api_token, settings.http_timeout_s
    clients: list[Any] = []
    missing: dict[str, str] = {}

    def make(module: str, cls: str, url: str) -> Any:
        try:
            mod = __import__(module, fromlist=[cls])
            client = getattr(mod, cls)(url, token=token, timeout_s=timeout)
        except (ImportError, AttributeError) as exc:
            missing[module] = f"{type(exc).__name__}: {exc}"
            return None
        clients.append(client)
        return client

    twin = make("shared.clients.twin", "TwinClient", settings.gateway_url or settings.twin_url)
    est = make("shared.clients.estimator", "EstimatorClient", settings.estimator_url)
    ds = make("shared.clients.datastore", "DatastoreClient", settings.datastore_url)
    return Adapters(
        gateway=None if twin is None else GatewayAdapter(twin),
        estimator=None if est is None else EstimatorAdapter(est),
        recorder=None if ds is None else RecorderAdapter(ds),
        clients=clients, missing=missing,
    )
