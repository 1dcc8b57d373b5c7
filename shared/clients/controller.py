"""Typed client of the controller service (DESIGN §7)."""

from __future__ import annotations

from typing import Any

from shared.clients.base import ServiceClient
from shared.schemas.controller import CycleRequest, CycleResult, SolveRequest, SolveResult


class ControllerClient(ServiceClient):
    service = "controller"

    def solve(self, request: SolveRequest) -> SolveResult:
        """``POST /solve``: the OCP for the given data (pure)."""
        return self.send_model("POST", "/solve", request, SolveResult, idempotent=True)

    def cycle(self, request: CycleRequest, *, record: bool = True) -> CycleResult:
        """``POST /cycles``: one control cycle of a run at step k (idempotent per step).

        ``record=False``: the answer carries no record (``record`` None), for a caller that
        needs only ``replayed`` and ``inputs``."""
        return self.send_model("POST", "/cycles", request, CycleResult,
                               params=None if record else {"record": False},
                               idempotent=True)   # a recorded step is replayed

    def solvers(self) -> dict[str, Any]:
        return dict(self.request("GET", "/solvers").json())
