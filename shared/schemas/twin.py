"""Twin-only API schemas: what a simulated building can answer and a real one cannot.

Nothing here is part of the building gateway API (:mod:`shared.schemas.gateway`) that a real
site serves; a controller that uses it works against the twin only (issue 17, item 4).
"""

from __future__ import annotations

from typing import Annotated, Self

from pydantic import Field, StrictFloat, model_validator

from shared.schemas.base import ApiModel, StepIndex

MAX_ORACLE_HORIZON_STEPS = 336
"""Longest plan an oracle request may carry (one week of 30-minute steps)."""

PlanPowerKw = Annotated[StrictFloat, Field(ge=-1e5, le=1e5)]


class ResidualOracleRequest(ApiModel):
    """A plan of zone heating and cooling for n = 0..N−1, from the simulation's current step k.

    Shapes, units and signs are those of the controller's plan (``Plan.q_heat_kw``,
    ``Plan.q_cool_kw``): heating ≥ 0 per building zone, cooling ≤ 0 per zone [kW]. Battery and
    CHP do not act on zone temperatures, so they are not part of it.
    """

    step: StepIndex = Field(description="the step k the simulation must be at")
    q_heat_kw: list[list[PlanPowerKw]] = Field(
        min_length=1, max_length=MAX_ORACLE_HORIZON_STEPS,
        description="heating [kW] ≥ 0, N rows × building zones")
    q_cool_kw: list[list[PlanPowerKw]] = Field(
        min_length=1, max_length=MAX_ORACLE_HORIZON_STEPS,
        description="cooling [kW] ≤ 0, N rows × zones")

    @model_validator(mode="after")
    def _same_length(self) -> Self:
        if len(self.q_heat_kw) != len(self.q_cool_kw):
            raise ValueError("q_heat_kw and q_cool_kw need the same number of rows N")
        return self

    @property
    def horizon(self) -> int:
        return len(self.q_heat_kw)


class ResidualOracle(ApiModel):
    """The true one-step residuals along a plan (DESIGN §5), from the twin's own physics.

    ε(n|k) = x(n+1) − (A x(n) + B u(n) + S d(n)) with x the zone (air-node) temperatures
    without sensor noise, u what the plant delivered, d = [θ_air(k+n) of the data set, the
    gray-box model's Q_other]: the residual the datastore records for step k+n when the plan
    is applied as given.
    """

    step: StepIndex = Field(description="the step k the residuals start at")
    eps_k: list[list[StrictFloat]] = Field(description="ε(n|k) [K], N rows × zones")
    theta_degc: list[list[StrictFloat]] = Field(
        description="true zone temperatures x(n) [°C] along the plan, N+1 rows, row 0 = x(k)")
    q_heat_delivered_kw: list[list[StrictFloat]] = Field(
        description="heating the plant delivered [kW], N rows × building zones")
    q_cool_delivered_kw: list[list[StrictFloat]] = Field(
        description="cooling the plant delivered [kW], N rows × zones")
