"""Datastore API schemas (DESIGN §7): runs and per-step records."""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    Field,
    Strict,
    TypeAdapter,
    ValidationError,
    WithJsonSchema,
)

from shared.schemas.base import TIMESTAMP_PATTERN, ApiModel, AwareDatetime, Integer, NotAFlag
from shared.schemas.estimator import Selection


def _finite_json(value: Any) -> Any:
    """Free-form JSON must be finite too: NaN/inf nested in it are refused like elsewhere."""
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError("NaN and infinite numbers are not allowed")
        if isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, list | tuple):
            stack.extend(v)
    return value


FreeJson = Annotated[dict[str, Any], AfterValidator(_finite_json)]
"""A JSON object of any shape whose numbers are finite."""

JSON_NUMBER_ABS_MAX = 1e15
"""Largest magnitude of a number in a record's free-form parts (``delivered``) and its
diagnostics (objective, cost terms): far beyond any kW, kWh, € or K a building produces, and
small enough that every such number converts to a float64 exactly enough to store and sum."""

MODEL_VERSION_MAX = 2**31 - 1
SOLVER_ITERATIONS_MAX = 1_000_000
"""Most iterations a solve may report: 50 times the largest cap the controller gives a solver
(OSQP's 20 000; PIQP 250, Clarabel 200), room for a simplex solver's count on a week's horizon."""
SOLVE_TIME_MAX_S = 86_400.0
"""A day: no solve of a 30-minute control cycle takes longer [s]."""

STEP_MAX = 10_000_000
"""Largest step index: 570 years of 30-minute steps."""

_DELIVERED_SCALARS = (bool, int, float, str, type(None))


def _delivered_json(value: dict[str, Any] | None) -> dict[str, Any] | None:
    """What the gateway delivered: per key a number, a flat list of numbers (or nulls), a flag
    or a text — the shapes the columnar reads flatten to ``delivered_<key>[_<i>]``."""
    if value is None:
        return None
    for key, v in value.items():
        items = v if isinstance(v, list) else [v]
        for item in items:
            if not isinstance(item, _DELIVERED_SCALARS) or (
                    isinstance(v, list) and isinstance(item, bool | str)):
                raise ValueError(f"delivered.{key}: a number, a flag, a text, null or a flat "
                                 "list of numbers")
            # abs() before any float(): an int beyond float64 compares without overflowing
            if isinstance(item, int | float) and not isinstance(item, bool) and not (
                    abs(item) <= JSON_NUMBER_ABS_MAX):
                raise ValueError(f"delivered.{key}: numbers must be finite and at most "
                                 f"{JSON_NUMBER_ABS_MAX:g} in magnitude")
    return value


_DELIVERED_NUMBER = {"type": "number", "minimum": -JSON_NUMBER_ABS_MAX,
                     "maximum": JSON_NUMBER_ABS_MAX}
DELIVERED_VALUE_SCHEMA: dict[str, Any] = {"anyOf": [
    _DELIVERED_NUMBER, {"type": "boolean"}, {"type": "string"}, {"type": "null"},
    {"type": "array", "items": {"anyOf": [_DELIVERED_NUMBER, {"type": "null"}]}},
]}

DeliveredJson = Annotated[
    dict[str, Any] | None,
    AfterValidator(_delivered_json),
    WithJsonSchema({"anyOf": [{"type": "object", "additionalProperties": DELIVERED_VALUE_SCHEMA},
                              {"type": "null"}]}),
]
"""``StepRecord.delivered``: free-form keys (the gateway's), values validated by shape."""

Number = Annotated[float, Strict()]
"""A float field of a record: JSON numbers only (integers too; not a flag or a text)."""

DiagnosticNumber = Annotated[float, Strict(),
                             Field(ge=-JSON_NUMBER_ABS_MAX, le=JSON_NUMBER_ABS_MAX)]
"""A solver diagnostic or cost term: a number (a flag is not read as 0 or 1)."""


COST_TERMS: dict[str, str] = {
    # the OCP's terms of J for the plan (services/controller/ocp.py, DESIGN §2.3)
    "comfort_k2": "comfort term [K²]",
    "server_k": "server band term [K]",
    "gas_boiler_eur": "boiler gas [€]",
    "gas_chp_eur": "CHP gas [€]",
    "import_eur": "grid import [€]",
    "export_credit_eur": "grid export credit [€]",
    "peak_eur": "peak charge [€]",
    "peak_excess_kw": "import above the month's peak [kW]",
    "monetary_eur": "the monetary terms together [€]",
    "comfort_weighted": "weighted comfort term in J",
    "server_weighted": "weighted server term in J",
    "monetary_weighted": "weighted monetary term in J",
    "gas_boiler_weighted": "weighted boiler gas in J",
    "gas_chp_weighted": "weighted CHP gas in J",
    "import_weighted": "weighted import in J",
    "export_credit_weighted": "weighted export credit in J",
    "peak_weighted": "weighted peak charge in J",
    "regularization": "Σ (P / 100 kW)² over the plan's powers [-]",
    "regularization_weighted": "λ · regularization in J",
    "objective": "J of the plan",
    # what the control cycle adds (services/controller/cycle.py)
    "month_peak_kw": "the month's import peak before the step [kW]",
    "q_rad_kw": "boiler heat of the applied move [kW]",
    "solver_overhead_s": "cvxpy's time around the solver [s]",
    "state_not_good": "1: the measured state was not good",
    "held_since_step": "a held step's last step with a good state",
    "released": "1: nothing was written, the site's own control ran the step",
    "oracle_passes": "times ε̃ was asked of the twin's oracle",
}
"""``StepRecord.cost_terms``: the keys a record may hold (the datastore refuses others)."""

DEGRADED_FLAGS: dict[str, str] = {
    "boundary_not_good": "a boundary measurement was not good",
    "unread_points": "points never read (null in the measurement): recorded as the plan's "
                     "prediction, the forecast or the description's initial state",
    "held_previous_plan": "the state was not good: the previous plan's move was applied",
    "released_to_local_control": "nothing was written: the site's own control runs the step",
    "e_bat_clipped": "the measured battery energy lay outside its limits",
    "residual_planned_inputs": "the residual was formed with planned, not delivered, inputs",
    "estimator_unavailable": "no ε̃ from the estimator: ε̃ = 0",
    "estimator_bad_shape": "the estimator's ε̃ had the wrong shape: ε̃ = 0",
    "oracle_no_plan": "no plan to ask the oracle along",
    "oracle_unavailable": "the twin's oracle did not answer",
    "oracle_bad_shape": "the oracle's ε̃ had the wrong shape",
    "solver_failed": "the solve failed: the previous plan's next move or the rule-based move",
}
"""``StepRecord.degraded``: the flags a record's entries start with (the controller's)."""
DEGRADED_PATTERN = ("^(?:" + "|".join(DEGRADED_FLAGS) + r")(?:: [\s\S]*)?$")
"""A ``degraded`` entry: a flag, alone or followed by ``: `` and its reason."""

SIM_START_KEY = "sim_start_utc"
N_STEPS_KEY = "n_steps"
RUN_CONFIG_DESCRIPTION = (
    "free-form, finite JSON. A simulated run (`ems run`, `ems study`) states its period, "
    f"which the datastore holds it to: `{SIM_START_KEY}`, the time of step 0, within the run's "
    f"year ± 1, and `{N_STEPS_KEY}`: its steps are 0..n_steps−1 at `{SIM_START_KEY}` + k·T_s, "
    "and it is finished only with all of them stored. Both keys are read together, and are "
    "fixed once the run is created. A run without them (a site's schedule, a building "
    "demo): its first stored step fixes its time axis, whose step 0 must lie within the "
    "run's year ± 1, and it is finished with at least one step stored.")

_PERIOD_START = TypeAdapter(AwareDatetime)
_PERIOD_STEPS = TypeAdapter(Annotated[int, Field(ge=1, le=STEP_MAX), NotAFlag])


@dataclass(frozen=True)
class RunPeriod:
    """A simulated run's period (:data:`RUN_CONFIG_DESCRIPTION`): step 0's time, its steps."""

    start_utc: datetime
    n_steps: int


def period_keys(config: dict[str, Any]) -> dict[str, Any]:
    """The period keys a config holds, validated; raises ValueError naming a bad one."""
    out: dict[str, Any] = {}
    for key, adapter in ((SIM_START_KEY, _PERIOD_START), (N_STEPS_KEY, _PERIOD_STEPS)):
        if key in config:
            try:
                out[key] = adapter.validate_python(config[key])
            except ValidationError as exc:
                msg = exc.errors()[0]["msg"].removeprefix("Value error, ")
                raise ValueError(f"config.{key}: {msg}") from None
    return out


def run_period(config: dict[str, Any] | None) -> RunPeriod | None:
    """The period a run's config states, or None (no period, or one this code cannot read:
    a run stored before the datastore checked it)."""
    try:
        keys = period_keys(config or {})
    except ValueError:
        return None
    if SIM_START_KEY in keys and N_STEPS_KEY in keys:
        return RunPeriod(keys[SIM_START_KEY], keys[N_STEPS_KEY])
    return None


def year_window_utc(year: int) -> tuple[datetime, datetime]:
    """Where a run's step 0 may lie [UTC, half-open): its year, or the year before (a warm-up
    before 1 January, a schedule's first day) or after."""
    return datetime(year - 1, 1, 1, tzinfo=UTC), datetime(year + 2, 1, 1, tzinfo=UTC)


RunConfig = Annotated[
    dict[str, Any], AfterValidator(_finite_json),
    WithJsonSchema({"type": "object", "additionalProperties": True, "properties": {
        SIM_START_KEY: {"type": "string", "format": "date-time", "pattern": TIMESTAMP_PATTERN},
        N_STEPS_KEY: {"type": "integer", "minimum": 1, "maximum": STEP_MAX}}}),
]
"""``Run.config``: free-form JSON; the datastore checks its period keys (422, 409)."""


class RunStatus(StrEnum):
    created = "created"
    running = "running"
    finished = "finished"
    failed = "failed"


class RunCreate(ApiModel):
    run_id: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.-]{1,64}$",
                               description="chosen id; generated when absent")
    scenario: str = Field(pattern=r"^[A-Za-z0-9_-]{1,16}$", description="S0..S5 or custom")
    year: Integer = Field(ge=1990, le=2100)
    dataset: str
    building_fingerprint: str
    code_version: str
    config: RunConfig = Field(default_factory=dict, description=RUN_CONFIG_DESCRIPTION)


class Run(RunCreate):
    run_id: str
    status: RunStatus = RunStatus.created
    last_step: Integer | None = Field(
        default=None,
        description="last completed step: every step from the run's first stored step up to it "
        "is stored; None if none (the orchestrator resumes at last_step + 1)",
    )
    created_utc: AwareDatetime
    updated_utc: AwareDatetime | None = None


class RunStatusInfo(ApiModel):
    """What the orchestrator resumes from."""

    run_id: str
    status: RunStatus
    last_step: Integer | None = Field(default=None,
                                        description="last completed step, None if none")
    n_steps: Integer = Field(ge=0, description="number of stored steps")
    latest_step: Integer | None = Field(
        default=None, description="the highest stored step, None if none: later than "
        "last_step when steps in between are missing (a scheduled run's missed cycles)")


class RunUpdate(ApiModel):
    status: RunStatus | None = Field(
        default=None, description="moves only forward; `finished` needs the run's steps "
        "(all `n_steps` of a simulated run, else at least one)")
    config: RunConfig | None = Field(default=None, description="the new config; its period "
                                     "keys cannot change (409)")


class Move(ApiModel):
    """One step's set-points (the plan's first move, or a fallback; the plan's next move is
    kept with the record as ``StepRecord.next_move``)."""

    q_heat_kw: list[Number]
    q_cool_kw: list[Number]
    p_bat_kw: Number
    p_chp_kw: Number
    q_rad_kw: Number
    p_grid_kw: Number


class StepRecord(ApiModel):
    """Everything one control cycle at step k saw, decided and predicted (DESIGN §5–7).

    Per-zone lists follow the building description's zone order.
    """

    step: Integer = Field(ge=0, le=STEP_MAX, description="step k from the run's start, ≥ 0")
    time_utc: AwareDatetime = Field(description="the run's start + k·T_s: the time of step 0 "
                                    "in the run's config, else the first stored step's time "
                                    "fixes the start")
    warmup: Annotated[bool, Strict()] = Field(
        description="warm-up step: excluded from metrics and training")
    # measured at k
    theta_degc: list[Number] = Field(description="measured x(k) [°C]")
    e_bat_kwh: Number
    theta_air_degc: Number
    p_dem_kw: Number
    p_server_kw: list[Number]
    p_pv_kw: Number
    tod_h: Number = Field(ge=0, lt=24, description="local time of day [h]")
    dow: Integer = Field(ge=0, le=6, description="local day of week, Monday = 0")
    # decided at k (the plan's first move, written to the gateway)
    q_heat_kw: list[Number]
    q_cool_kw: list[Number]
    p_bat_kw: Number
    p_chp_kw: Number
    p_grid_kw: Number = Field(description="planned grid power for step k [kW]")
    # delivered over k−1 → k, as the gateway reported at k
    delivered: DeliveredJson = None
    next_move: Move | None = Field(
        default=None, description="the plan's move for step k+1 (planned at k): what the "
        "controller applies at k+1 if its solve then fails")
    # predictions
    x_hat_next_degc: list[Number] = Field(description="x̂(1|k) with ε̃(0|k) included [°C]")
    eps_tilde_0: list[Number] = Field(description="ε̃(0|k) [K]")
    eps_tilde_horizon: list[list[Number]] | None = Field(default=None, description="ε̃(n|k) [K]")
    residual_prev: list[Number] | None = Field(
        default=None, description="ε(k−1) from x(k−1), x(k), delivered u(k−1), measured d(k−1) [K]"
    )
    model_name: str | None = None
    model_version: Annotated[int, Field(ge=1, le=MODEL_VERSION_MAX), NotAFlag] | None = None
    # solver
    solver: str | None = None
    solver_status: str | None = None
    solve_time_s: Annotated[Number, Field(ge=0, le=SOLVE_TIME_MAX_S)] | None = None
    solver_iterations: Annotated[int, Field(ge=0, le=SOLVER_ITERATIONS_MAX), NotAFlag] | None = None
    objective: DiagnosticNumber | None = None
    cost_terms: dict[str, DiagnosticNumber] = Field(
        default_factory=dict, description="the cycle's cost terms and markers; keys: "
        + ", ".join(f"`{k}` ({v})" for k, v in COST_TERMS.items()))
    degraded: list[str] = Field(
        default=[], description="degradation flags, each `<flag>` or `<flag>: <reason>`; "
        "flags: " + ", ".join(f"`{k}` ({v})" for k, v in DEGRADED_FLAGS.items()))


class StepBatch(ApiModel):
    """Steps of one run, written all or nothing (DESIGN §7 idempotence)."""

    steps: list[StepRecord] = Field(max_length=20_000)


class StepBatchResult(ApiModel):
    written: Integer = Field(description="steps newly stored")
    unchanged: Integer = Field(description="steps already stored with the same content "
                                 "(no-ops)")
    last_step: Integer | None = Field(description="the run's last completed step after the "
                                        "write")


class StepColumns(ApiModel):
    """Steps of one run as columns (``GET /runs/{id}/columns?format=json``).

    Always holds ``step``. Per-zone lists are flattened to ``<field>_<i>`` (i 1-based, zone
    order of the building description), e.g. ``theta_degc_1`` … ``theta_degc_9``; a missing
    list (e.g. ``residual_prev`` of the first step) gives ``null`` in every ``<field>_<i>``.
    ``time_utc`` is ISO 8601 UTC; ``degraded`` a list of strings; ``cost_terms`` an object.
    """

    run_id: str
    n_rows: Integer
    columns: dict[str, list[Any]]


class TrainingQuery(ApiModel):
    """Residuals plus features for several runs and time windows in one call (DESIGN §5)."""

    selections: list[Selection] = Field(min_length=1, max_length=64)
    as_of_utc: AwareDatetime | None = Field(
        default=None,
        description="reference time of ``last_months`` windows (e.g. the retraining time); "
        "a selection with last_months falls back to its end_utc",
    )
    timezone: str | None = Field(
        default=None,
        description="IANA zone in which calendar months are counted; default: the building's",
    )


class TrainingData(ApiModel):
    """One row per usable step j: the features at j and the target ε(j) as columns.

    Columns: ``run_id``, ``step``, ``time_utc`` (ISO strings), every name of
    ``BUILDING_FEATURES`` and ``SERVER_FEATURES``, and ``eps_<i>`` for zone i (1-based).
    Warm-up steps and steps without a residual are left out.

    Row j of a run uses the stored measurements of steps j, j−1 and j−2 (the θ_air lags) and
    the target ε(j) = ``residual_prev`` of step j+1; a row whose j−1, j−2 or j+1 record is
    missing is left out too. Rows are ordered by selection, then step; a step selected twice
    appears once.
    """

    n_rows: Integer
    columns: dict[str, list[Any]]
    selection_rows: list[Integer] = Field(default=[], description="rows contributed per selection")
    fingerprint: str = Field(default="", description="sha256 of the rows' stored content hashes")
