"""What the operator's page shows, built from what the services answer.

:class:`UiBackend` is a client of the services' REST APIs (typed clients of ``shared.clients``)
and of the study reports in the data directory; it holds no state of its own. Every method
returns plain JSON-ready data for one view of the page.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from services.ui.reports import (
    OpenedFile,
    find_report,
    listed_file,
    open_for_answer,
    open_report_file,
    report_index,
)
from shared.boundary.store import load_span
from shared.building import Building
from shared.clients.controller import ControllerClient
from shared.clients.datastore import DatastoreClient
from shared.clients.estimator import EstimatorClient
from shared.clients.twin import TwinClient
from shared.downsample import minmax_buckets
from shared.energy import DAY, MONTH, Period, energy_kpis, energy_summary
from shared.errors import Conflict, CorruptArtifact, EmsError, InvalidInput, NotFound
from shared.plant import battery_energy_next_kwh
from shared.schemas.alarms import SEVERITY_ORDER, Alarm
from shared.schemas.controller import RELEASED_KEY, STATE_NOT_GOOD_KEY, SolveRequest
from shared.schemas.datastore import StepRecord
from shared.schemas.gateway import Forecast, Quality
from shared.step_frame import read_run_frame

# cost_terms keys the controller writes (services/controller/cycle.py); read, never written here
MONTH_PEAK_KEY = "month_peak_kw"
RELEASED_STATUS = "released"

RECENT_HOURS = 24.0
"""The "now" view shows the zone temperatures of the last day."""

HISTORY_GROUPS: dict[str, tuple[str, ...]] = {
    "temperatures": ("theta_degc", "theta_air_degc"),
    "inputs": ("q_heat_kw", "q_cool_kw", "p_chp_kw", "p_bat_kw", "p_grid_kw", "e_bat_kwh",
               "p_pv_kw", "p_dem_kw"),
    "residuals": ("residual_prev", "eps_tilde_0"),
}
"""The history view's signal groups → datastore columnar fields."""

ENERGY_UNITS = {"kwh": "kWh", "kw": "kW", "eur": "€"}
"""The energy summary's columns end in their unit: ``_kwh``, ``_kw``, ``_eur``."""

STUDY_TABLES = (("summary.csv", "Tracking error per scenario and year [10⁻³ K]"),
                ("kpis.csv", "Energy and cost KPIs per run"),
                ("versions.csv", "Versions per run"))
REPORTS_DIR = "reports"


@dataclass
class UiPorts:
    """What the ui is wired with: the services the page reads (``gateway`` is the twin or a
    building gateway). ``services.ui.app.create_app`` builds them from the settings; tests
    give clients over in-process apps."""

    datastore: DatastoreClient
    estimator: EstimatorClient
    controller: ControllerClient
    gateway: TwinClient

    def all(self) -> list[Any]:
        return [self.datastore, self.estimator, self.controller, self.gateway]

    def close(self) -> None:
        for c in self.all():
            c.close()


def _num(v: Any) -> float | None:
    """A JSON number, or None for a missing or non-finite value."""
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _list(a: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(v) else float(v) for v in a.tolist()]


class UiBackend:
    """The page's views over the services (``clients``) and the study reports (``data_dir``)."""

    def __init__(self, building: Building, clients: UiPorts, data_dir: Path,
                 history_points: int) -> None:
        self.b = building
        self.c = clients
        self.data_dir = data_dir
        self.history_points = history_points
        self.ts_s = building.ocp.ts_s

    # --- building ---------------------------------------------------------------------
    def building(self) -> dict[str, Any]:
        b, ocp = self.b, self.b.ocp
        names = b.zone_names
        refs: list[dict[str, Any]] = []
        for i, z in enumerate(b.zones):
            if i in set(b.server_idx.tolist()):
                lo, hi = ocp.server_band_degc
                refs.append({"zone": z.name, "kind": "server", "reference_degc": None,
                             "low_degc": lo, "high_degc": hi})
            else:
                refs.append({"zone": z.name, "kind": "building",
                             "reference_degc": ocp.theta_set_degc, "low_degc": None,
                             "high_degc": None})
        return {
            "name": b.name, "zones": names,
            "building_zones": [names[i] for i in b.building_idx],
            "server_zones": [names[i] for i in b.server_idx],
            "references": refs, "ts_s": self.ts_s, "horizon_steps": ocp.horizon_steps,
            "e_bat_min_kwh": b.plant.e_bat_min_kwh, "e_bat_max_kwh": b.plant.e_bat_max_kwh,
            "e_bat_capacity_kwh": b.plant.e_bat_capacity_kwh,
            "p_grid_min_kw": b.plant.p_grid_min_kw, "p_grid_max_kw": b.plant.p_grid_max_kw,
            "timezone": b.site.timezone,
        }

    def services(self) -> dict[str, bool]:
        return {c.service: c.is_ready() for c in self.c.all()}

    def runs(self) -> list[dict[str, Any]]:
        return [r.model_dump(mode="json") for r in self.c.datastore.list_runs()]

    # --- alarms (issue 30 item 1: the datastore raises and clears them) ---------------
    def alarms(self, active: bool | None, limit: int) -> dict[str, Any]:
        """The alarms asked for (newest first) and what every view's header shows: how many
        are active and the most severe of them."""
        open_ = self.c.datastore.list_alarms(active=True)
        shown = open_ if active else self.c.datastore.list_alarms(active=active, limit=limit)
        worst = max((SEVERITY_ORDER.index(a.severity) for a in open_), default=None)
        return {"alarms": [a.model_dump(mode="json") for a in shown[:limit]],
                "active": len(open_),
                "unacknowledged": sum(a.acked_by is None for a in open_),
                "most_severe": None if worst is None else SEVERITY_ORDER[worst].value}

    def ack_alarm(self, alarm_id: int, authorization: str | None) -> dict[str, Any]:
        """Acknowledge at the datastore *as the operator*: with the bearer token the page
        sent (the datastore checks its ``operate`` and records its name), not the ui's own
        (which it sends only on an open stack, without tokens)."""
        headers = {"Authorization": authorization} if authorization else {}
        answer = self.c.datastore.request("POST", f"/alarms/{int(alarm_id)}/ack",
                                          headers=headers)
        return Alarm.model_validate_json(answer.content).model_dump(mode="json")

    # --- now --------------------------------------------------------------------------
    def _last_record(self, run_id: str) -> StepRecord:
        status = self.c.datastore.run_status(run_id)
        if status.last_step is None:
            raise NotFound(f"run {run_id} has no steps yet", run_id=run_id)
        rec = self.c.datastore.get_step(run_id, status.last_step)
        if rec is None:  # pragma: no cover - last_step is a stored step by definition
            raise NotFound(f"step {status.last_step} of run {run_id} is not stored")
        return rec

    def now(self, run_id: str) -> dict[str, Any]:
        """The last cycle: zones against references, battery, grid against the month's peak,
        status and degraded flags, the last day's temperatures, the gateway's qualities."""
        run = self.c.datastore.get_run(run_id)
        rec = self._last_record(run_id)
        peak_before = float(rec.cost_terms.get(MONTH_PEAK_KEY, 0.0))
        zones = []
        for ref, theta, x_hat in zip(self.building()["references"], rec.theta_degc,
                                     rec.x_hat_next_degc, strict=True):
            lo, hi, r = ref["low_degc"], ref["high_degc"], ref["reference_degc"]
            outside = (lo is not None and theta < lo) or (hi is not None and theta > hi)
            zones.append({**ref, "theta_degc": theta, "x_hat_next_degc": x_hat,
                          "deviation_k": None if r is None else theta - r,
                          "outside_band": bool(outside)})
        recent_from = rec.time_utc - timedelta(hours=RECENT_HOURS)
        recent = self._columns(run_id, ("theta_degc",), start_utc=recent_from,
                               end_utc=rec.time_utc + timedelta(seconds=self.ts_s))
        return {
            "run": run.model_dump(mode="json"),
            "step": rec.step, "time_utc": rec.time_utc.isoformat(), "warmup": rec.warmup,
            "zones": zones,
            "battery": {"e_bat_kwh": rec.e_bat_kwh, "p_bat_kw": rec.p_bat_kw,
                        "min_kwh": self.b.plant.e_bat_min_kwh,
                        "max_kwh": self.b.plant.e_bat_max_kwh,
                        "soc": rec.e_bat_kwh / self.b.plant.e_bat_capacity_kwh},
            "grid": {"p_grid_kw": rec.p_grid_kw, "month_peak_before_kw": peak_before,
                     "month_peak_kw": max(peak_before, rec.p_grid_kw, 0.0),
                     "p_chp_kw": rec.p_chp_kw, "p_pv_kw": rec.p_pv_kw, "p_dem_kw": rec.p_dem_kw},
            "cycle": {"solver": rec.solver, "solver_status": rec.solver_status,
                      "solve_time_s": rec.solve_time_s, "iterations": rec.solver_iterations,
                      "objective": rec.objective, "model_name": rec.model_name,
                      "model_version": rec.model_version,
                      "model_note": self._model_note(rec.model_name, rec.model_version),
                      "degraded": rec.degraded},
            "recent": recent,
            "qualities": self._qualities(run_id, rec),
        }

    def _model_note(self, name: str | None, version: int | None) -> str | None:
        """The registry's note of the version that decided the step (why it was trained:
        the orchestrator writes scenario, year and step), None without a model or note."""
        if not name or version is None:
            return None
        try:
            return self.c.estimator.version(name, version).note
        except EmsError:   # a deleted version, an unreachable registry: no note, the card stays
            return None

    def _qualities(self, run_id: str, rec: StepRecord) -> dict[str, Any]:
        """The live measurement's point qualities, where a gateway serves the run's building."""
        sim = self._live_simulation(rec)
        if sim is None:
            return {"available": False, "detail": "no live simulation or building of this run "
                    f"at {self.c.gateway.service}"}
        meas = self.c.gateway.measurements(sim.id)
        points = [{"point": n, "quality": q.quality.value, "detail": q.detail,
                   "source_time_utc": None if q.source_time_utc is None
                   else q.source_time_utc.isoformat()} for n, q in sorted(meas.quality.items())]
        bad = [p for p in points if p["quality"] != Quality.good.value]
        return {"available": True, "simulation_id": sim.id, "step": meas.step,
                "n_points": len(points), "n_good": len(points) - len(bad), "not_good": bad,
                "points": points}

    def _live_simulation(self, rec: StepRecord) -> Any:
        """The gateway simulation (or building) this run's records come from: the one that
        started at the run's step 0 and stands at the last record's step or the next."""
        start = rec.time_utc - timedelta(seconds=self.ts_s * rec.step)
        try:
            sims = self.c.gateway.list_simulations()
        except EmsError:
            return None
        for sim in sims:
            if sim.start_utc == start and sim.step in (rec.step, rec.step + 1):
                return sim
        return None

    # --- plan -------------------------------------------------------------------------
    def plan(self, run_id: str, step: int | None = None) -> dict[str, Any]:
        """The 24-hour plan of a cycle (the last by default), re-solved by the controller.

        The controller keeps no plan beyond a cycle (its record holds the first move and ε̃ over
        the horizon), and its OCP solve is deterministic (issue 18, reproducible runs): ``POST
        /solve`` with the record's state, ε̃(n|k), month's peak and solver and the cycle's
        forecast gives the cycle's plan again. The forecast is the recorded boundary of steps
        k..k+N−1 when they are stored (the twin's forecast is perfect), else the live
        gateway's at k (or at k+1 with step k's boundary in front), else the run's data set
        in the data directory (a finished run's last N−1 steps, or a live run whose twin has
        moved on past k+1 while the page asked). How well the first move
        of the re-solved plan matches the recorded one is part of the answer.
        """
        rec = (self._last_record(run_id) if step is None
               else self.c.datastore.get_step(run_id, step))
        if rec is None:
            raise NotFound(f"step {step} of run {run_id} is not stored", run_id=run_id,
                           step=step)
        if rec.solver_status == RELEASED_STATUS or rec.cost_terms.get(RELEASED_KEY):
            raise Conflict(f"step {rec.step} was released to local control: the controller "
                           "planned nothing", step=rec.step)
        k = rec.step
        n = len(rec.eps_tilde_horizon) if rec.eps_tilde_horizon else self.b.ocp.horizon_steps
        theta, e_bat, state_from = rec.theta_degc, rec.e_bat_kwh, "measured x(k)"
        if rec.cost_terms.get(STATE_NOT_GOOD_KEY):
            prev = self.c.datastore.get_step(run_id, k - 1) if k > 0 else None
            if prev is None:
                raise Conflict(f"step {k} acted on a held state whose previous record is "
                               "missing", step=k)
            theta = prev.x_hat_next_degc
            e_bat = float(battery_energy_next_kwh(prev.e_bat_kwh, prev.p_bat_kw,
                                                  self.b.ocp.ts_h))
            state_from = "held: x̂(k|k−1) of the previous plan"
        e_bat = float(np.clip(e_bat, self.b.plant.e_bat_min_kwh, self.b.plant.e_bat_max_kwh))
        times, boundary, source = self._plan_forecast(run_id, rec, n)
        req = SolveRequest(
            theta_degc=theta, e_bat_kwh=e_bat, theta_air_degc=boundary["theta_air_degc"],
            p_dem_kw=boundary["p_dem_kw"], p_pv_kw=boundary["p_pv_kw"],
            eps_tilde_k=rec.eps_tilde_horizon if rec.eps_tilde_horizon and len(
                rec.eps_tilde_horizon) == n else None,
            month_peak_kw=max(0.0, float(rec.cost_terms.get(MONTH_PEAK_KEY, 0.0))),
            solver=rec.solver if rec.solver and re.fullmatch(r"[A-Za-z_]{1,16}", rec.solver)
            else None)
        result = self.c.controller.solve(req)
        if not result.ok or result.plan is None:
            raise Conflict(f"the re-solve of step {k} failed: {result.diagnostics.status}",
                           step=k, solver_status=result.diagnostics.status)
        plan = result.plan
        first = np.concatenate([np.array(plan.q_heat_kw[0]), np.array(plan.q_cool_kw[0]),
                                [plan.p_bat_kw[0], plan.p_chp_kw[0]]])
        recorded = np.concatenate([rec.q_heat_kw, rec.q_cool_kw, [rec.p_bat_kw, rec.p_chp_kw]])
        eps = (np.array(rec.eps_tilde_horizon) if rec.eps_tilde_horizon
               else np.zeros((n, self.b.n_zones)))
        t0 = rec.time_utc
        return {
            "run_id": run_id, "step": k, "time_utc": t0.isoformat(),
            "x_time_s": [(t0 + timedelta(seconds=self.ts_s * i)).timestamp()
                         for i in range(n + 1)],
            "forecast_source": source, "state_from": state_from,
            "plan": plan.model_dump(), "eps_tilde_k": eps.tolist(),
            "boundary": boundary, "objective": result.objective,
            "cost_terms": result.cost_terms, "solver": result.diagnostics.solver,
            "first_move_max_abs_diff_kw": float(np.max(np.abs(first - recorded))),
            "recorded_degraded": rec.degraded, "forecast_time_utc": times,
        }

    def _plan_forecast(self, run_id: str, rec: StepRecord, n: int
                       ) -> tuple[list[str], dict[str, list[float]], str]:
        k = rec.step
        fields = ("theta_air_degc", "p_dem_kw", "p_pv_kw")
        cols = self.c.datastore.read_columns(run_id, ["time_utc", *fields], start_step=k,
                                             end_step=k + n)
        if cols["step"] == list(range(k, k + n)):
            return (list(cols["time_utc"]), {f: [float(v) for v in cols[f]] for f in fields},
                    "recorded boundary of steps k..k+N−1 (the twin's perfect forecast)")
        sim = self._live_simulation(rec)
        if sim is None:
            dataset = self._dataset_forecast(run_id, rec, n)
            if dataset is not None:
                return dataset
            raise Conflict(f"no forecast for step {k}: steps {k}..{k + n - 1} are not all "
                           f"recorded, no live simulation of the run is at step {k} or "
                           f"{k + 1}, and the run's data set does not cover them", step=k)
        if sim.step == k:
            fc = self.c.gateway.forecast(sim.id, n)
            return ([t.isoformat() for t in fc.time_utc], _boundary(fc, 0, n),
                    f"live forecast of {self.c.gateway.service} simulation {sim.id} at step k")
        tail_fc = self.c.gateway.forecast(sim.id, n - 1) if n > 1 else None
        head = {"theta_air_degc": [rec.theta_air_degc], "p_dem_kw": [rec.p_dem_kw],
                "p_pv_kw": [rec.p_pv_kw]}
        tail = (_boundary(tail_fc, 0, n - 1) if tail_fc is not None
                else {f: [] for f in fields})
        times = [rec.time_utc.isoformat()] + ([t.isoformat() for t in tail_fc.time_utc]
                                               if tail_fc is not None else [])
        return (times, {f: head[f] + tail[f] for f in fields},
                f"step k's recorded boundary and the live forecast of {self.c.gateway.service} "
                f"simulation {sim.id} from step k+1")

    def _dataset_forecast(self, run_id: str, rec: StepRecord, n: int
                          ) -> tuple[list[str], dict[str, list[float]], str] | None:
        """Steps k..k+N−1 of the run's boundary data set, read from the data directory the
        ui shares with the twin: the rows the twin's forecast at k was cut from (its forecast
        is perfect, ``services/twin/simulations.py``). This is the plan's forecast for the
        last N−1 steps of a run (not all recorded) once its simulation has moved on or
        ended; None when this data directory does not hold the data set (a real site's run,
        a data set built elsewhere; the ui never builds one) or it does not reach k+N−1."""
        dataset = self.c.datastore.get_run(run_id).dataset
        start = pd.Timestamp(rec.time_utc)
        try:
            frame = load_span(dataset, start, start + pd.Timedelta(seconds=self.ts_s * n),
                              self.data_dir, building=self.b, build_missing=False)
        except (NotFound, InvalidInput, CorruptArtifact, Conflict):
            return None   # never built here: the page only reads
        fields = ("theta_air_degc", "p_dem_kw", "p_pv_kw")
        return ([t.isoformat() for t in frame.index.to_pydatetime()],
                {f: frame[f].to_numpy(dtype=float).tolist() for f in fields},
                f"data set {dataset} at steps k..k+N−1 (what the twin's perfect forecast "
                "reads)")

    # --- history ----------------------------------------------------------------------
    def _period(self, run_id: str, start_utc: datetime | None, end_utc: datetime | None,
                last_hours: float | None) -> tuple[datetime | None, datetime | None,
                                                   datetime | None]:
        """The half-open period asked for and the run's last recorded instant: ``last_hours``
        (a preset: 24 h, 7 d, …) is the period of that length ending with the run's last
        recorded step, in the run's own time (a finished run's last day, not today's)."""
        status = self.c.datastore.run_status(run_id)   # 404 for an unknown run
        last = (None if status.last_step is None
                else self.c.datastore.get_step(run_id, status.last_step))
        last_utc = None if last is None else last.time_utc
        if last_hours is not None:
            if start_utc is not None:
                raise InvalidInput("give start_utc or last_hours, not both", field="last_hours")
            end_utc = None
            if last_utc is not None:
                start_utc = (last_utc + timedelta(seconds=self.ts_s)
                             - timedelta(hours=last_hours))
        return start_utc, end_utc, last_utc

    def _history_frame(self, run_id: str, group: str, start_utc: datetime | None,
                       end_utc: datetime | None, last_hours: float | None
                       ) -> tuple[pd.DataFrame, dict[str, Any]]:
        """The group's columns over the period at full resolution, and what the answer says
        of the period (its bounds, the run's last step, the warm-up spans in it)."""
        if group not in HISTORY_GROUPS:
            raise InvalidInput(f"unknown group {group!r}; known: {', '.join(HISTORY_GROUPS)}",
                               field="group")
        start_utc, end_utc, last_utc = self._period(run_id, start_utc, end_utc, last_hours)
        fields = HISTORY_GROUPS[group]
        frame = self.c.datastore.read_columns_frame(run_id, ["time_utc", "warmup", *fields],
                                                    start_utc=start_utc, end_utc=end_utc)
        x = _seconds(frame)
        flags = (frame["warmup"].to_numpy(dtype=bool) if len(frame)
                 else np.zeros(0, dtype=bool))
        names = [c for c in frame.columns if c not in ("step", "time_utc", "warmup")
                 and any(c == f or c.startswith(f + "_") for f in fields)]
        meta = {"run_id": run_id, "group": group, "zones": self.b.zone_names,
                "start_utc": None if start_utc is None else start_utc.isoformat(),
                "end_utc": None if end_utc is None else end_utc.isoformat(),
                "run_last_utc": None if last_utc is None else last_utc.isoformat(),
                "warmup_spans_s": _spans(x, flags, self.ts_s)}
        return frame[["step", "time_utc", *names]], meta

    def _columns(self, run_id: str, fields: tuple[str, ...], *,
                 start_utc: datetime | None = None, end_utc: datetime | None = None,
                 max_points: int | None = None) -> dict[str, Any]:
        """Columns of a run over a period, min/max-downsampled to ``max_points`` rows."""
        frame = self.c.datastore.read_columns_frame(run_id, ["time_utc", *fields],
                                                    start_utc=start_utc, end_utc=end_utc)
        names = [c for c in frame.columns if c not in ("step", "time_utc")
                 and any(c == f or c.startswith(f + "_") for f in fields)]
        return self._downsampled(frame[["step", "time_utc", *names]], max_points)

    def _downsampled(self, frame: pd.DataFrame, max_points: int | None) -> dict[str, Any]:
        names = [c for c in frame.columns if c not in ("step", "time_utc", "warmup")]
        series = {c: frame[c].to_numpy(dtype=float) for c in names}
        ds = minmax_buckets(_seconds(frame), series, max_points or self.history_points)
        return {"n_steps": len(frame), "bucket_steps": ds.bucket_steps,
                "x_time_s": ds.x.tolist(),
                "series": {k: _list(v) for k, v in ds.series.items()}}

    def history(self, run_id: str, group: str, start_utc: datetime | None,
                end_utc: datetime | None, points: int | None,
                last_hours: float | None = None) -> dict[str, Any]:
        """A group's signals over a period, min/max-bucketed to at most ``points`` rows (the
        page asks for its chart's width in pixels), with the period's warm-up spans."""
        frame, meta = self._history_frame(run_id, group, start_utc, end_utc, last_hours)
        return {**meta, **self._downsampled(frame, points)}

    def history_csv(self, run_id: str, group: str, start_utc: datetime | None,
                    end_utc: datetime | None, points: int | None,
                    last_hours: float | None = None, *, full: bool = False,
                    max_rows: int = 100_000) -> Iterator[str]:
        """The history as CSV text, in chunks: the rows :meth:`history` answers (``full``
        false: the buckets the page shows), or every recorded step of the period (``full``),
        refused (422) above ``max_rows``. Numbers are written as Python's shortest repr,
        so they read back equal to the JSON answer's; an empty cell is a missing value.

        The data are read and the bound checked before the first chunk: a refusal is a
        problem-details answer, never a cut-off file."""
        frame, _ = self._history_frame(run_id, group, start_utc, end_utc, last_hours)
        if full:
            if len(frame) > max_rows:
                raise InvalidInput(
                    f"the period holds {len(frame)} steps: a full-resolution CSV has at most "
                    f"{max_rows} rows (EMS_UI_CSV_MAX_ROWS); choose a shorter period",
                    field="resolution", n_steps=len(frame), max_rows=max_rows)
            table = frame.copy()
            table["time_utc"] = _iso_utc(_seconds(frame))
            table = table[["time_utc", "step", *[c for c in frame.columns
                                                 if c not in ("step", "time_utc")]]]
        else:
            d = self._downsampled(frame, points)
            table = pd.DataFrame({"time_utc": _iso_utc(np.asarray(d["x_time_s"])),
                                  **{k: np.array([np.nan if v is None else v for v in col],
                                                 dtype=float)
                                     for k, col in d["series"].items()}})
        return _csv_chunks(table)

    # --- energy and cost --------------------------------------------------------------
    def energy(self, run_id: str, period: Period) -> dict[str, Any]:
        """Energy and cost per local day or month and the run's totals, from the recorded
        steps by the report's own functions (``shared.energy``: what ``ems report`` writes
        to ``monthly_energy.csv`` and ``kpis.csv``), with what the plant delivered preferred
        over the plan, as ``ems study`` reports them."""
        if period not in (DAY, MONTH):
            raise InvalidInput(f"unknown period {period!r}; known: day, month",
                               field="period")
        status = self.c.datastore.run_status(run_id)   # 404 for an unknown run
        out: dict[str, Any] = {"run_id": run_id, "period": period,
                               "timezone": self.b.site.timezone, "units": ENERGY_UNITS,
                               "rows": [], "totals": None}
        if status.last_step is None:
            return out
        frame = read_run_frame(self.c.datastore, run_id, self.b, delivered=True,
                               extra=("p_bat_kw", "p_pv_kw"))
        if frame["warmup"].all():
            return out
        table = energy_summary(frame, self.b, period)
        out["rows"] = [{period: str(key), **{c: _num(row[c]) for c in table.columns}}
                       for key, row in table.iterrows()]
        out["totals"] = {k: _num(v) for k, v in energy_kpis(frame, self.b).items()}
        return out

    # --- models -----------------------------------------------------------------------
    def models(self) -> list[dict[str, Any]]:
        out = []
        for m in self.c.estimator.list_models():
            versions = self.c.estimator.versions(m.name, include_deleted=True)
            out.append({
                "name": m.name, "latest_version": m.latest_version, "aliases": m.aliases,
                "versions": [{
                    "version": v.version, "created_utc": v.created_utc.isoformat(),
                    "as_of": None if v.as_of is None else v.as_of.isoformat(),
                    "deleted": bool(getattr(v, "deleted", False)),
                    "n_rows": v.n_rows, "n_train": v.n_train, "n_holdout": v.n_holdout,
                    "rows_per_run": v.rows_per_run,
                    "data_start_utc": v.data_start_utc.isoformat(),
                    "data_end_utc": v.data_end_utc.isoformat(),
                    "selections": [s.model_dump(mode="json") for s in v.resolved_selections],
                    "groups": [{"group": g.group, "kind": g.spec.model_dump(mode="json"),
                                "zones": g.zones,
                                "holdout_mae_k": g.holdout_mae_k} for g in v.groups],
                    "code_version": v.code_version, "seed": v.seed, "note": v.note,
                    "data_fingerprint_sha256": v.data_fingerprint_sha256,
                    "aliases": sorted(a for a, n in m.aliases.items() if n == v.version),
                } for v in versions],
            })
        return out

    def model_usage(self, run_id: str) -> dict[str, Any]:
        """Which model version decided which steps of a run: runs of equal (name, version)."""
        cols = self.c.datastore.read_columns(run_id, ["time_utc", "model_name",
                                                      "model_version"])
        segments: list[dict[str, Any]] = []
        for step, t, name, version in zip(cols["step"], cols["time_utc"], cols["model_name"],
                                          cols["model_version"], strict=True):
            v = None if version is None or (isinstance(version, float)
                                            and not math.isfinite(version)) else int(version)
            last = segments[-1] if segments else None
            if last and last["model_name"] == name and last["model_version"] == v \
                    and last["last_step"] == step - 1:
                last["last_step"], last["last_utc"] = step, t
                last["n_steps"] += 1
            else:
                segments.append({"model_name": name, "model_version": v, "first_step": step,
                                 "last_step": step, "first_utc": t, "last_utc": t,
                                 "n_steps": 1})
        return {"run_id": run_id, "segments": segments}

    # --- studies ----------------------------------------------------------------------
    # Every name a request gives is looked up in the listing of the reports directory;
    # only names from that listing are opened (services/ui/reports.py).
    def _reports(self) -> Path:
        return self.data_dir / REPORTS_DIR

    def studies(self) -> list[dict[str, Any]]:
        return [{"study": r.name, "modified_utc": r.modified_utc.isoformat()}
                for _, r in sorted(report_index(self._reports()).items())]

    def study(self, study: str) -> dict[str, Any]:
        report = find_report(self._reports(), study)
        tables = []
        for name, title in STUDY_TABLES:
            if name not in report.files:
                continue
            with open_report_file(self._reports(), report, name) as fh:
                rows = list(csv.reader(io.TextIOWrapper(fh, encoding="utf-8", newline="")))
            tables.append({"file": name, "title": title, "header": rows[0] if rows else [],
                           "rows": rows[1:]})
        return {"study": report.name, "tables": tables, "figures": report.figures,
                "files": sorted(report.files)}

    def study_file(self, study: str, name: str) -> tuple[str, OpenedFile]:
        """A listed file of a listed report, opened: its listed name and its bytes."""
        report = find_report(self._reports(), study)
        listed = listed_file(report, name)
        return listed, open_for_answer(self._reports(), report, listed)

    # --- live updates -----------------------------------------------------------------
    def run_marks(self) -> dict[str, list[Any]]:
        """Per run its status and last step: what the live-update stream watches."""
        return {r.run_id: [r.status.value, r.last_step] for r in self.c.datastore.list_runs()}


CSV_CHUNK_ROWS = 2000
"""Rows per chunk of a streamed CSV answer."""


def _seconds(frame: pd.DataFrame) -> np.ndarray:
    """``time_utc`` as UNIX seconds (the charts' x)."""
    if not len(frame):
        return np.zeros(0)
    return frame["time_utc"].astype("int64").to_numpy() / 1e6   # µs → s


def _iso_utc(x_s: np.ndarray) -> list[str]:
    """UNIX seconds as ISO 8601 UTC instants (``2023-02-01T12:30:00+00:00``)."""
    return [datetime.fromtimestamp(float(v), UTC).isoformat() for v in x_s]


def _spans(x_s: np.ndarray, flags: np.ndarray, ts_s: float) -> list[list[float]]:
    """Contiguous runs of flagged steps as ``[first step's time, last step's time + ts]``
    [UNIX s]: the warm-up as a shaded band covers the whole of its last step."""
    spans: list[list[float]] = []
    i, n = 0, len(flags)
    while i < n:
        if not flags[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and flags[j + 1]:
            j += 1
        spans.append([float(x_s[i]), float(x_s[j]) + ts_s])
        i = j + 1
    return spans


def _csv_chunks(table: pd.DataFrame) -> Iterator[str]:
    """A table as CSV text in chunks of rows, the header first (floats as their repr)."""
    yield ",".join(table.columns) + "\n"
    for i in range(0, len(table), CSV_CHUNK_ROWS):
        yield table.iloc[i:i + CSV_CHUNK_ROWS].to_csv(header=False, index=False,
                                                       lineterminator="\n")


def _boundary(fc: Forecast, first: int, n: int) -> dict[str, list[float]]:
    return {"theta_air_degc": fc.theta_air_degc[first:first + n],
            "p_dem_kw": fc.p_dem_kw[first:first + n], "p_pv_kw": fc.p_pv_kw[first:first + n]}
