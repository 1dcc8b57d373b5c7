"""Controller API schemas (DESIGN §2.3, §7): the pure OCP solve and one control cycle.

Per-zone lists follow the building description's zone order; heating lists hold the building
(heated) zones only. Signs follow DESIGN §2.2: supply positive, consumption negative.
Shapes that depend on the building (zone count, horizon N, battery limits) are checked by the
controller against its building description and answered with 422 problem details.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Self

from pydantic import Field, StrictFloat, model_validator

from shared.schemas.base import ApiModel, Integer, NotAFlag, StepIndex
from shared.schemas.datastore import Move, StepRecord
from shared.schemas.gateway import Inputs

MAX_HORIZON_STEPS = 336
"""Longest horizon a request may carry (one week of 30-minute steps)."""

TemperatureDegc = Annotated[StrictFloat, Field(ge=-50, le=80)]
"""A physically possible temperature [°C]."""
ResidualK = Annotated[StrictFloat, Field(ge=-50, le=50)]
"""A residual-estimate step change [K]."""
PowerKw = Annotated[StrictFloat, Field(ge=-1e5, le=1e5)]

RUN_ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"

# keys of a step record's cost_terms that the controller writes (services/controller/cycle.py)
# and the orchestrator, the identification and the ui read
STATE_NOT_GOOD_KEY = "state_not_good"
"""cost_terms key (1.0): the record's measured state (θ, E) was not good; it is not learnt
from, and the next cycle forms no residual from it."""
HELD_SINCE_KEY = "held_since_step"
"""cost_terms key: a held step's last step with a good state (the plan it holds is from then)."""
RELEASED_KEY = "released"
"""cost_terms key (1.0): nothing was written at this step; the site's own control runs it."""


class PriceOverride(ApiModel):
    """Prices for this solve; a field left out keeps the building description's value."""

    c_gas_eur_per_kwh: StrictFloat | None = Field(default=None, ge=0, le=10)
    c_buy_eur_per_kwh: StrictFloat | None = Field(default=None, ge=0, le=10)
    c_sell_eur_per_kwh: StrictFloat | None = Field(default=None, ge=0, le=10)
    c_peak_eur_per_kw: StrictFloat | None = Field(default=None, ge=0, le=1000)


class SolveRequest(ApiModel):
    """Everything the OCP needs at step k (DESIGN §2.3); forecasts cover steps k..k+N−1."""

    theta_degc: list[TemperatureDegc] = Field(
        max_length=64, description="measured zone temperatures x(k) [°C], one per zone")
    e_bat_kwh: StrictFloat = Field(ge=0, le=1e5, description="battery energy E(k) [kWh]")
    theta_air_degc: list[TemperatureDegc] = Field(
        min_length=1, max_length=MAX_HORIZON_STEPS, description="ambient forecast [°C], N values")
    p_dem_kw: list[Annotated[StrictFloat, Field(ge=-1e5, le=0)]] = Field(
        min_length=1, max_length=MAX_HORIZON_STEPS,
        description="electrical load forecast [kW], ≤ 0, N values")
    p_pv_kw: list[Annotated[StrictFloat, Field(ge=0, le=1e5)]] = Field(
        min_length=1, max_length=MAX_HORIZON_STEPS, description="PV forecast [kW], ≥ 0, N values")
    eps_tilde_k: list[list[ResidualK]] | None = Field(
        default=None, max_length=MAX_HORIZON_STEPS,
        description="ε̃(n|k) [K], N rows × one per zone; None: zeros (no compensation)")
    prices: PriceOverride | None = Field(default=None, description="None: the building's prices")
    weight_monetary: StrictFloat | None = Field(
        default=None, ge=0, le=1000,
        description="weight of J_mon in J; None: the building's (0.01); 0: comfort only")
    month_peak_kw: StrictFloat = Field(
        default=0.0, ge=0, le=1e5, description="highest grid import so far this month [kW]")
    solver: str | None = Field(default=None, pattern=r"^[A-Za-z_]{1,16}$",
                               description="PIQP, CLARABEL, OSQP, HIGHS, GUROBI; None: default")

    @model_validator(mode="after")
    def _lengths(self) -> Self:
        n = len(self.theta_air_degc)
        if len(self.p_dem_kw) != n or len(self.p_pv_kw) != n:
            raise ValueError("theta_air_degc, p_dem_kw and p_pv_kw must have the same length N")
        if self.eps_tilde_k is not None:
            if len(self.eps_tilde_k) != n:
                raise ValueError("eps_tilde_k needs N rows, one per forecast step")
            widths = {len(r) for r in self.eps_tilde_k}
            if widths != {len(self.theta_degc)}:
                raise ValueError("every eps_tilde_k row needs one value per zone")
        return self


class Plan(ApiModel):
    """The optimal plan for n = 0..N−1 and the predicted states for n = 0..N."""

    q_heat_kw: list[list[StrictFloat]] = Field(description="heating [kW] ≥ 0, N × building zones")
    q_cool_kw: list[list[StrictFloat]] = Field(description="cooling [kW] ≤ 0, N × zones")
    p_bat_kw: list[StrictFloat] = Field(description="battery [kW], > 0 charges")
    p_chp_kw: list[StrictFloat] = Field(description="CHP electrical power [kW] ≥ 0")
    q_chp_kw: list[StrictFloat] = Field(description="CHP heat [kW] ≥ 0")
    q_rad_kw: list[StrictFloat] = Field(description="boiler heat [kW] ≥ 0")
    q_dump_kw: list[StrictFloat] = Field(
        description="CHP heat the emergency cooler rejects [kW] ≥ 0 (Σ Q_heat = Q_rad + Q_chp − "
        "Q_dump)")
    p_grid_kw: list[StrictFloat] = Field(description="grid power [kW], > 0 imports")
    p_import_kw: list[StrictFloat] = Field(description="grid import part [kW] ≥ 0")
    p_export_kw: list[StrictFloat] = Field(description="grid export part [kW] ≥ 0")
    e_bat_kwh: list[StrictFloat] = Field(description="battery energy E(n|k) [kWh], N+1 values")
    theta_degc: list[list[StrictFloat]] = Field(
        description="predicted zone temperatures θ(n|k) [°C], N+1 rows, row 0 = x(k)")


class SolveDiagnostics(ApiModel):
    solver: str
    status: str = Field(description="cvxpy status (optimal, optimal_inaccurate, …)")
    ok: bool
    iterations: Integer | None = None
    solve_time_s: StrictFloat | None = Field(default=None, description="the solver's own time [s]")
    overhead_time_s: StrictFloat | None = Field(
        default=None, description="cvxpy parameter handling, interface and unpacking [s]")
    wall_time_s: StrictFloat
    build_time_s: StrictFloat = Field(description="time the OCP took to build (once per building) [s]")
    error: str | None = None
    max_balance_error_kw: StrictFloat | None = None
    max_coupling_error_kw: StrictFloat | None = None


class SolveResult(ApiModel):
    """Plan, predicted states, every cost term and the solver's diagnostics."""

    ok: bool
    objective: StrictFloat | None = None
    cost_terms: dict[str, StrictFloat] = Field(
        default={}, description="comfort [K²], server [K], monetary terms [€], *_weighted in J")
    plan: Plan | None = None
    first_move: Move | None = None
    x_hat_next_degc: list[StrictFloat] | None = Field(
        default=None, description="x̂(1|k) including ε̃(0|k) [°C]")
    diagnostics: SolveDiagnostics


class EpsSource(StrEnum):
    """Where a cycle's ε̃(n|k) comes from."""

    estimator = "estimator"   # the run's residual model (none: ε̃ = 0)
    oracle = "oracle"         # twin only: the true residual along the plan (issue 17 item 4)


MODEL_BUILDING_KEY = "model_building"
"""``Run.config`` key of the building description the run's controller model is built from
(the whole description as JSON), when it is not the controller's own."""
FINGERPRINT_PATTERN = r"^[0-9a-f]{16}$"
"""``shared.building.Building.fingerprint``: 16 hex digits."""

ORACLE_MODEL_NAME = "oracle"
"""``StepRecord.model_name`` of a cycle whose ε̃ came from the twin's residual oracle."""
MAX_ORACLE_PASSES = 5


class CycleRequest(ApiModel):
    """One control cycle of a run at step k (DESIGN §1, §7)."""

    run_id: str = Field(pattern=RUN_ID_PATTERN)
    simulation_id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$",
                               description="the gateway's simulation (or building) id")
    step: StepIndex = Field(description="the step k the gateway's measurement must be at")
    model_name: str | None = Field(
        default=None, max_length=128, description="residual model; None: ε̃ = 0 (scenario S0)")
    model_alias: str | None = Field(default=None, max_length=64,
                                    description="alias such as 'active' (default when a model)")
    model_version: Annotated[int, Field(ge=1, le=2**31 - 1), NotAFlag] | None = None
    month_peak_kw: StrictFloat | None = Field(
        default=None, ge=0, le=1e5,
        description="this month's import peak before k [kW]; None: derived from the datastore")
    warmup: bool = Field(default=False, description="warm-up step (excluded from metrics)")
    solver: str | None = Field(default=None, pattern=r"^[A-Za-z_]{1,16}$")
    eps_source: EpsSource = Field(
        default=EpsSource.estimator,
        description="estimator: ε̃ from the run's model (none: 0); oracle (twin only): the "
                    "twin's true residual along the previous plan shifted by a step, then "
                    "along each new plan, re-solved; a real building refuses it (422)")
    oracle_passes: Integer = Field(
        default=2, ge=1, le=MAX_ORACLE_PASSES,
        description="oracle: how many times ε̃ is asked for along a plan and the OCP solved")
    weight_monetary: StrictFloat | None = Field(
        default=None, ge=0, le=1000,
        description="weight of J_mon in J for this run; None: the building's; 0: comfort only")
    model_building_fingerprint: str | None = Field(
        default=None, pattern=FINGERPRINT_PATTERN,
        description="the controller's model is the building description in the run's config "
                    f"(`{MODEL_BUILDING_KEY}`) with this fingerprint (e.g. one `ems identify` "
                    "fitted), not the controller's own; None: its own. It must fit the "
                    "controller's building: only the thermal parameters may differ (else 422)")
    strict: bool = Field(
        default=False,
        description="study mode (issue 26): a service the cycle needs for ε̃ that cannot "
                    "serve it — the estimator (unreachable, an error, a wrong shape) or, with "
                    "eps_source 'oracle', the twin's oracle — answers 503 with the service in "
                    "`service` and records nothing, so the caller can send the same step "
                    "again, instead of recording a step degraded to ε̃ = 0 (false, the default: "
                    "a building's cycle degrades and flags it in `degraded`). Other "
                    "degradations (a failed solve, measurements not good) are still recorded "
                    "and flagged")

    @model_validator(mode="after")
    def _one_ref(self) -> Self:
        if self.eps_source is EpsSource.oracle and self.model_name is not None:
            raise ValueError("eps_source 'oracle' takes no model_name (ε̃ comes from the twin)")
        if self.eps_source is EpsSource.oracle and self.model_building_fingerprint is not None:
            raise ValueError("eps_source 'oracle' gives the twin's residual against the nominal "
                             "model: it takes no model_building_fingerprint")
        if self.model_alias is not None and self.model_version is not None:
            raise ValueError("give at most one of model_alias and model_version")
        if self.model_name is None and (self.model_alias or self.model_version):
            raise ValueError("model_alias/model_version need a model_name")
        return self


class CycleResult(ApiModel):
    """What the cycle did: the record it stored, the inputs it wrote, how it degraded."""

    run_id: str
    step: StepIndex
    replayed: bool = Field(description="step already recorded: the stored record, no new solve")
    inputs: Inputs = Field(description="what was written to the gateway for step k")
    record: StepRecord | None = Field(
        description="the step's record as stored; null when the cycle was asked with "
                    "`record=false` (a caller that reads records from the datastore)")
    degraded: list[str] = Field(default=[], description="degradation flags with reasons")
