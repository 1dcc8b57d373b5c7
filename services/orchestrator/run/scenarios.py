"""The study protocol of DESIGN.md §6 as data: scenarios, their training plans, the run list.

Pure: no HTTP, no database. The runner asks this module *whether* to retrain at a step and
*on what*; the estimator does the training.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timedelta
from enum import StrEnum
from zoneinfo import ZoneInfo

from shared.building import Building
from shared.schemas.estimator import Selection

S_PER_DAY = 86_400


class Retrain(StrEnum):
    never = "never"
    once = "once"        # at the first evaluated step
    monthly = "monthly"  # at the first evaluated step of every calendar month


@dataclass(frozen=True)
class Scenario:
    """What a scenario's estimator is trained on, and when (DESIGN §6 table)."""

    name: str
    description: str
    retrain: Retrain
    own_data: bool = False            # this run's own (non-warm-up) data so far
    prior_source: str | None = None   # "S0 Y-1" or "S0 Y": a whole S0 run
    last_months: int | None = None    # rolling window relative to the training time
    eps_source: str = "estimator"     # "oracle": ε̃ is the twin's true residual (twin only)
    weight_monetary: float | None = None   # weight of J_mon; None: the building's, 0: comfort only
    model_source: str | None = None   # "S0 Y-1": the controller's model identified from that run

    @property
    def prior_offset(self) -> int | None:
        """Which year's S0 run the scenario borrows, relative to its own (−1, 0) or None."""
        return _OFFSETS.get(self.prior_source or "")

    @property
    def model_offset(self) -> int | None:
        """Which year's S0 run the controller's model is identified from (−1) or None (the
        building description's nominal model)."""
        return _OFFSETS.get(self.model_source or "")

    @property
    def needs_offsets(self) -> tuple[int, ...]:
        """The years (relative) whose S0 runs must finish first."""
        offs = {o for o in (self.prior_offset, self.model_offset) if o is not None}
        return tuple(sorted(offs))


_OFFSETS = {"S0 Y-1": -1, "S0 Y": 0}


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("S0", "no compensation, ε̃ = 0", Retrain.never),
        Scenario("S1", "own data so far, retrained monthly; January uncompensated",
                 Retrain.monthly, own_data=True),
        Scenario("S2", "own data so far + the whole S0 run of Y−1, monthly",
                 Retrain.monthly, own_data=True, prior_source="S0 Y-1"),
        Scenario("S3", "like S2, last 12 calendar months only, monthly",
                 Retrain.monthly, own_data=True, prior_source="S0 Y-1", last_months=12),
        Scenario("S4", "the whole S0 run of Y−1, trained once", Retrain.once,
                 prior_source="S0 Y-1"),
        Scenario("S5", "the S0 run of Y itself (perfect information), trained once",
                 Retrain.once, prior_source="S0 Y"),
        # Where the tracking error comes from (issue 17 item 4): no estimation error at all
        Scenario("SO", "oracle: ε̃ = the true residual from the twin", Retrain.never,
                 eps_source="oracle"),
        Scenario("SOc", "oracle, comfort only: monetary weight 0", Retrain.never,
                 eps_source="oracle", weight_monetary=0.0),
        # The study with an identified model (issue 17 item 3): the controller's gray-box
        # parameters fitted to the S0 run of Y−1 (`ems identify`), the twin unchanged
        Scenario("S0i", "no compensation, ε̃ = 0; controller model identified from the S0 "
                 "run of Y−1", Retrain.never, model_source="S0 Y-1"),
        Scenario("S1i", "like S1 (own data, monthly, January uncompensated) with the "
                 "controller model identified from the S0 run of Y−1", Retrain.monthly,
                 own_data=True, model_source="S0 Y-1"),
    )
}

ORACLE_SCENARIOS = ("SO", "SOc")
"""Scenarios that need the twin's residual oracle and no prior run (not in the default study)."""
IDENTIFIED_SCENARIOS = ("S0i", "S1i")
"""Scenarios whose controller model is identified from the S0 run of Y−1 (not in the default
study; ``ems study --model identified``)."""


def scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None


@dataclass(frozen=True)
class Period:
    """A run's simulated period in local time: warm-up, then [start, end), in steps of ``ts_s``.

    The time zone of ``start_local`` is the building's: local days, months and the retraining
    month boundaries are counted in it.
    """

    start_local: datetime
    end_local: datetime
    warmup_days: float
    ts_s: int

    def __post_init__(self) -> None:
        if self.start_local.tzinfo is None or self.end_local.tzinfo is None:
            raise ValueError("period bounds must be timezone-aware")
        if self.end_local <= self.start_local:
            raise ValueError("period end must come after its start")
        if self.ts_s <= 0 or S_PER_DAY % self.ts_s:
            raise ValueError(f"a step of {self.ts_s} s does not divide a day")

    @property
    def step(self) -> timedelta:
        return timedelta(seconds=self.ts_s)

    @property
    def steps_per_day(self) -> int:
        return S_PER_DAY // self.ts_s

    @property
    def warmup_steps(self) -> int:
        return round(self.warmup_days * self.steps_per_day)

    @property
    def sim_start_utc(self) -> datetime:
        """Where the twin simulation starts: the warm-up start (step 0)."""
        return (self.start_local - timedelta(days=self.warmup_days)).astimezone(ZoneInfo("UTC"))

    @property
    def n_steps(self) -> int:
        """Steps from the warm-up start to the period end (exclusive)."""
        span = self.end_local.astimezone(ZoneInfo("UTC")) - self.sim_start_utc
        return int(span / self.step)

    def time_utc(self, step: int) -> datetime:
        return self.sim_start_utc + step * self.step

    def local_time(self, step: int) -> datetime:
        """Step ``step``'s time in the period's (the building's) time zone."""
        return self.time_utc(step).astimezone(self.start_local.tzinfo)

    def is_warmup(self, step: int) -> bool:
        return step < self.warmup_steps


def year_period(year: int, building: Building, warmup_days: float = 7.0) -> Period:
    """A full study year: 1 January 00:00 local to the next 1 January, 7-day warm-up."""
    z = ZoneInfo(building.site.timezone)
    return Period(datetime(year, 1, 1, tzinfo=z), datetime(year + 1, 1, 1, tzinfo=z),
                  warmup_days, building.ocp.ts_s)


def quick_period(year: int, building: Building, *, start_day: int = 22, days: int = 14,
                 warmup_days: float = 2.0) -> Period:
    """A short period across the January/February boundary, so monthly retraining happens."""
    start = datetime(year, 1, start_day, tzinfo=ZoneInfo(building.site.timezone))
    return Period(start, start + timedelta(days=days), warmup_days, building.ocp.ts_s)


def retrain_due(sc: Scenario, period: Period, step: int) -> bool:
    """Whether the estimator is (re)trained just before the cycle at ``step`` (month starts in
    the period's time zone)."""
    if sc.retrain is Retrain.never or period.is_warmup(step):
        return False
    first = step == period.warmup_steps
    if sc.retrain is Retrain.once:
        return first
    now, prev = period.local_time(step), period.local_time(step - 1)
    month_start = (now.year, now.month) != (prev.year, prev.month)
    if sc.prior_source is None:
        # Own data only: nothing to learn from at the first step (S1's January is uncompensated).
        return month_start and not first
    return first or month_start


def training_selections(
    sc: Scenario,
    *,
    run_id: str,
    as_of_utc: datetime,
    prior_run_id: str | None,
    own_has_data: bool = True,
) -> list[Selection]:
    """The datastore selections the scenario trains on at ``as_of_utc`` (DESIGN §6).

    ``own_has_data`` is False at a run's first evaluated step: its own data are all warm-up
    then, so S2/S3 start from the prior run alone.
    """
    sels: list[Selection] = []
    if sc.prior_source is not None:
        if prior_run_id is None:
            raise ValueError(f"{sc.name} needs the {sc.prior_source} run, which is missing")
        sels.append(Selection(run_id=prior_run_id, last_months=sc.last_months))
    if sc.own_data and own_has_data:
        sels.append(Selection(run_id=run_id, end_utc=as_of_utc, last_months=sc.last_months))
    return sels


@dataclass(frozen=True)
class RunSpec:
    """One run of the study."""

    scenario: str
    year: int
    period: Period = field(compare=False)
    dataset: str = "synthetic-seed42"
    needs: tuple[tuple[str, int], ...] = ()   # (scenario, year) runs that must finish first

    @property
    def key(self) -> tuple[str, int]:
        return (self.scenario, self.year)

    @property
    def uid(self) -> tuple[str, str, int]:
        """The run's identity across data sets (a study over several seeds holds one run per
        scenario, year and data set)."""
        return (self.dataset, self.scenario, self.year)

    @property
    def need_uids(self) -> tuple[tuple[str, str, int], ...]:
        """The runs this one waits for: its ``needs`` in its own data set."""
        return tuple((self.dataset, name, year) for name, year in self.needs)


def study_runs(
    building: Building,
    *,
    s0_years: tuple[int, ...] = (2021, 2022, 2023),
    eval_years: tuple[int, ...] = (2022, 2023),
    scenarios: tuple[str, ...] = ("S1", "S2", "S3", "S4", "S5"),
    quick: bool = False,
    dataset: str = "synthetic-seed42",
    oracle: bool = False,
    identified: bool = False,
) -> list[RunSpec]:
    """The protocol: S0 for every year, then S1–S5 for each evaluation year with their needs;
    ``oracle`` adds SO and SOc for each evaluation year (issue 17 item 4), ``identified`` S0i
    and S1i (issue 17 item 3)."""
    def period(year: int) -> Period:
        return quick_period(year, building) if quick else year_period(year, building)

    runs = [RunSpec("S0", y, period(y), dataset) for y in s0_years]
    if oracle:
        scenarios = (*scenarios, *(s for s in ORACLE_SCENARIOS if s not in scenarios))
    if identified:
        scenarios = (*scenarios, *(s for s in IDENTIFIED_SCENARIOS if s not in scenarios))
    for y in eval_years:
        for name in scenarios:
            needs = tuple(("S0", y + off) for off in scenario(name).needs_offsets)
            runs.append(RunSpec(name, y, period(y), dataset, needs))
    have = {r.key for r in runs}
    for r in runs:
        missing = [n for n in r.needs if n not in have]
        if missing:
            raise ValueError(f"{r.scenario} {r.year} needs {missing}, which the study lacks")
    return runs
