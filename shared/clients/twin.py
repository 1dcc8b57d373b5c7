"""Typed client of the twin service / any building gateway (DESIGN §7)."""

from __future__ import annotations

from pydantic import TypeAdapter

from shared.clients.base import ServiceClient
from shared.schemas.gateway import (
    AdvanceRequest,
    Forecast,
    Inputs,
    Measurement,
    Observation,
    Points,
    Simulation,
    SimulationCreate,
    Snapshot,
)
from shared.schemas.twin import ResidualOracle, ResidualOracleRequest

_SIMULATIONS = TypeAdapter(list[Simulation])


class TwinClient(ServiceClient):
    service = "twin"

    def points(self) -> Points:
        return self.get_model("/points", Points)

    def create_simulation(self, request: SimulationCreate) -> Simulation:
        return self.send_model("POST", "/simulations", request, Simulation)

    def list_simulations(self) -> list[Simulation]:
        return _SIMULATIONS.validate_python(self.request("GET", "/simulations").json())

    def get_simulation(self, sim_id: str) -> Simulation:
        return self.get_model(f"/simulations/{sim_id}", Simulation)

    def delete_simulation(self, sim_id: str) -> None:
        self.request("DELETE", f"/simulations/{sim_id}")

    def measurements(self, sim_id: str) -> Measurement:
        return self.get_model(f"/simulations/{sim_id}/measurements", Measurement)

    def put_inputs(self, sim_id: str, inputs: Inputs) -> Simulation:
        return self.send_model("PUT", f"/simulations/{sim_id}/inputs", inputs, Simulation)

    def advance(self, sim_id: str, expected_step: int) -> Simulation:
        """Step k → k+1 (a simulation); on a ``real_time`` gateway: wait until k+1 begins."""
        return self.send_model("POST", f"/simulations/{sim_id}/advance",
                               AdvanceRequest(expected_step=expected_step), Simulation,
                               idempotent=True)   # a repeated k → k+1 answers, not steps

    def forecast(self, sim_id: str, horizon: int = 48) -> Forecast:
        return self.get_model(f"/simulations/{sim_id}/forecast", Forecast,
                              params={"horizon": horizon})

    def observation(self, sim_id: str, horizon: int = 48) -> Observation:
        """Measurement and forecast at the current step k in one request."""
        return self.get_model(f"/simulations/{sim_id}/observation", Observation,
                              params={"horizon": horizon})

    def snapshot(self, sim_id: str) -> Snapshot:
        return self.get_model(f"/simulations/{sim_id}/state", Snapshot)

    def restore(self, sim_id: str, snapshot: Snapshot) -> Simulation:
        return self.send_model("PUT", f"/simulations/{sim_id}/state", snapshot, Simulation)

    def create_from_snapshot(self, snapshot: Snapshot) -> Simulation:
        return self.send_model("POST", "/simulations/from-snapshot", snapshot, Simulation)

    def residual_oracle(self, sim_id: str, request: ResidualOracleRequest) -> ResidualOracle:
        """Twin only: the true ε(n|k) along a plan; the simulation is left as it was (a real
        building gateway has no such endpoint: NotFound)."""
        return self.send_model("POST", f"/simulations/{sim_id}/residual-oracle", request,
                               ResidualOracle, idempotent=True)   # changes nothing
