"""The study report (DESIGN §6): tables, figures, their data as CSV, and ``report.md``.

Input: a table of runs and, per run, its step frame (the column contract of
:mod:`shared.step_frame`). The runs table needs ``run_id``, ``scenario`` and
``year``; ``dataset``, ``code_version``, ``building_fingerprint``, ``status`` and
``config`` are carried into the versions table when present (:func:`runs_table` builds it
from the datastore's ``Run`` models).

Output, in ``out_dir``:

==============================  ============================================================
``report.md``                   everything below, put together
``summary.csv`` / ``.md``       full-period WMARE, RMSE, WMRE [10⁻³ K] per scenario and year
``monthly_metrics.csv`` /       monthly WMARE, RMSE, WMRE [10⁻³ K] per scenario and year
``monthly_metrics.png``
``ware_letter_values.csv``,     WARE per step: letter values per run and the per-step data
``ware_steps.csv.gz``,
``ware_boxen.png``
``kpis.csv`` / ``.md``          energy, gas, peak and cost KPIs per run
``monthly_energy.csv``          the same per local month and run
``versions.csv`` / ``.md``      data set, code, building and estimator versions per run
``decomposition.csv``           where the tracking error comes from (with SO and SOc only)
``identified_model.csv``        the controller models identified for S0i/S1i: validation RMSE
                                and parameters at a bound, from their provenance (with them only)
==============================  ============================================================
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from services.orchestrator.study import metrics
from services.orchestrator.study.metrics import ErrorSource
from shared.building import Building
from shared.errors import InvalidInput
from shared.schemas.controller import MODEL_BUILDING_KEY
from shared.step_frame import (
    degraded_counts,
    normalize_step_frame,
    used_model_versions,
)

MILLI_K_PER_K = 1000.0
"""The report shows errors in 10⁻³ K (mK), like DESIGN §6's table."""

RUN_KEYS = ("run_id", "scenario", "year")
VERSION_COLUMNS = ("dataset", "code_version", "building_fingerprint", "status")
LETTER_VALUE_DEPTH = 6  # median, fourths, eighths … down to 1/64: enough for a year of steps
FIGURE_DPI = 120


DEGRADED_COLUMNS = ("run_id", "scenario", "year", "step", "warmup", "reason")


@dataclass
class StudyTables:
    """Every number of the report, as tables (kelvin converted to 10⁻³ K)."""

    summary: pd.DataFrame
    monthly: pd.DataFrame
    ware: pd.DataFrame
    letter_values: pd.DataFrame
    kpis: pd.DataFrame
    monthly_energy: pd.DataFrame
    versions: pd.DataFrame
    decomposition: pd.DataFrame = field(default_factory=pd.DataFrame)
    """Where the tracking error comes from (empty without the SO and SOc scenarios)."""
    identified: pd.DataFrame = field(default_factory=pd.DataFrame)
    """The identified controller models of the runs that have one (empty without them)."""
    degraded: pd.DataFrame = field(
        default_factory=lambda: pd.DataFrame(columns=list(DEGRADED_COLUMNS)))
    """Every degraded step of the runs, warm-up included: run, step, its flags (issue 26)."""


@dataclass
class StudyReport:
    out_dir: Path
    report_md: Path
    files: dict[str, Path] = field(default_factory=dict)
    tables: StudyTables | None = None


def runs_table(runs: Iterable[Any]) -> pd.DataFrame:
    """A runs table from datastore ``Run`` models (or dicts with the same keys)."""
    rows = []
    for run in runs:
        body = run.model_dump(mode="json") if hasattr(run, "model_dump") else dict(run)
        rows.append(body)
    return pd.DataFrame(rows)


_scenario_key = metrics.scenario_order


def _ordered_runs(runs: pd.DataFrame) -> pd.DataFrame:
    missing = [c for c in RUN_KEYS if c not in runs.columns]
    if missing:
        raise InvalidInput(f"runs table lacks columns: {', '.join(missing)}")
    if runs["run_id"].duplicated().any():
        raise InvalidInput("runs table lists a run twice")
    pairs = runs[["scenario", "year"]].astype(str).agg("/".join, axis=1)
    if pairs.duplicated().any():
        raise InvalidInput(f"more than one run for {pairs[pairs.duplicated()].iloc[0]}; "
                           "choose one run per scenario and year")
    order = sorted(runs.index, key=lambda i: (_scenario_key(str(runs.at[i, "scenario"])),
                                              int(runs.at[i, "year"])))
    return runs.loc[order].reset_index(drop=True)


def letter_values(values: np.ndarray, depth: int = LETTER_VALUE_DEPTH) -> dict[str, float]:
    """Tukey's letter values (Hofmann et al. 2017) as quantiles: M, F, E, D, C, B, A …

    Level d ≥ 1 spans the central 1 − 2^−d of the data; the median is level 1's centre.
    """
    v = np.asarray(values, float)
    out: dict[str, float] = {"n": float(v.size)}
    if v.size == 0:
        return out
    out["median"] = float(np.quantile(v, 0.5))
    for d in range(2, depth + 1):
        p = 0.5**d
        out[f"q{p:.5g}"] = float(np.quantile(v, p))
        out[f"q{1 - p:.5g}"] = float(np.quantile(v, 1 - p))
    out["min"], out["max"], out["mean"] = float(v.min()), float(v.max()), float(v.mean())
    return out


def study_tables(
    runs: pd.DataFrame,
    frames: Mapping[str, pd.DataFrame],
    building: Building,
    *,
    source: ErrorSource = "prediction",
) -> StudyTables:
    """Compute every table of the report; ``frames[run_id]`` is that run's step frame."""
    ordered = _ordered_runs(runs)
    summary, monthly, ware, letters, kpis, energy, versions = [], [], [], [], [], [], []
    degraded: list[dict[str, Any]] = []
    for row in ordered.itertuples(index=False):
        run_id = str(row.run_id)
        if run_id not in frames:
            raise InvalidInput(f"no step frame for run {run_id!r}")
        frame = normalize_step_frame(frames[run_id], building)
        keys = {"run_id": run_id, "scenario": str(row.scenario), "year": int(row.year)}
        m = metrics.run_metrics(frame, building, source=source)
        summary.append({**keys, "wmare_mk": m["wmare_k"] * MILLI_K_PER_K,
                        "rmse_mk": m["rmse_k"] * MILLI_K_PER_K,
                        "wmre_mk": m["wmre_k"] * MILLI_K_PER_K,
                        "n_error_steps": m["n_error_steps"], "n_steps": m["n_steps"]})
        mm = metrics.monthly_metrics(frame, building, source=source).reset_index()
        for col in ("wmare", "wmre", "rmse"):
            mm[f"{col}_mk"] = mm.pop(f"{col}_k") * MILLI_K_PER_K
        monthly.append(mm.assign(**keys))
        wf = metrics.ware_frame(frame, building, source=source)
        ware.append(pd.DataFrame({**keys, "step": wf["step"], "time_utc": wf["time_utc"],
                                  "month": wf["month"],
                                  "ware_mk": wf["ware_k"] * MILLI_K_PER_K,
                                  "wre_mk": wf["wre_k"] * MILLI_K_PER_K}))
        letters.append({**keys, **letter_values(wf["ware_k"].to_numpy() * MILLI_K_PER_K)})
        kpis.append({**keys, **metrics.energy_kpis(frame, building)})
        energy.append(metrics.monthly_energy(frame, building).reset_index().assign(**keys))
        evaluated = frame.loc[~frame["warmup"]]
        if "degraded" in frame.columns:
            hit = frame.loc[frame["degraded"] != ""]
            degraded.extend({**keys, "step": int(r.step), "warmup": bool(r.warmup),
                             "reason": str(r.degraded)} for r in hit.itertuples(index=False))
        versions.append({
            **keys,
            **{c: getattr(row, c) for c in VERSION_COLUMNS if c in ordered.columns},
            "models": " ".join(used_model_versions(evaluated)) or "none (ε̃ = 0)",
            "first_utc": evaluated["time_utc"].min() if len(evaluated) else None,
            "last_utc": evaluated["time_utc"].max() if len(evaluated) else None,
            "n_steps": len(evaluated),
            "n_warmup_steps": int(frame["warmup"].sum()),
            "eps_tilde_nonzero_share": _nonzero_share(evaluated, building),
            "degraded": ", ".join(f"{k}: {v}" for k, v in sorted(
                degraded_counts(evaluated).items())) or "none",
        })

    def first(cols: Sequence[str], df: pd.DataFrame) -> pd.DataFrame:
        return df[[*cols, *[c for c in df.columns if c not in cols]]]

    summary_df, monthly_df = pd.DataFrame(summary), pd.concat(monthly, ignore_index=True)
    rmse = pd.concat([
        summary_df[["scenario", "year", "rmse_mk"]].assign(period=metrics.FULL_PERIOD),
        monthly_df[["scenario", "year", "month", "rmse_mk"]].rename(columns={"month": "period"}),
    ], ignore_index=True)
    return StudyTables(
        decomposition=metrics.tracking_decomposition(rmse),
        identified=identified_models(ordered),
        summary=pd.DataFrame(summary),
        monthly=first([*RUN_KEYS, "month"], pd.concat(monthly, ignore_index=True)),
        ware=pd.concat(ware, ignore_index=True),
        letter_values=pd.DataFrame(letters),
        kpis=pd.DataFrame(kpis),
        monthly_energy=first([*RUN_KEYS, "month"], pd.concat(energy, ignore_index=True)),
        versions=pd.DataFrame(versions),
        degraded=pd.DataFrame(degraded, columns=list(DEGRADED_COLUMNS)),
    )


def identified_models(runs: pd.DataFrame) -> pd.DataFrame:
    """One row per identified controller model of the runs (``config.model_building``), from
    its provenance: the evaluation year, where it came from, the validation's C-weighted
    one-step and H-step RMSE, nominal against identified [10⁻³ K], and the parameters that
    ended at a bound. Empty when no run has one."""
    rows: dict[tuple[int, str], dict[str, Any]] = {}
    if "config" not in runs.columns:
        return pd.DataFrame()
    for row in runs.itertuples(index=False):
        cfg = row.config if isinstance(row.config, dict) else {}
        desc = cfg.get(MODEL_BUILDING_KEY)
        if not isinstance(desc, dict):
            continue
        prov = desc.get("provenance") or {}
        key = (int(row.year), str(desc.get("version")))
        if key in rows:
            rows[key]["runs"] += f" {row.scenario}"
            continue
        weighted = prov.get("validation_rmse_k", {}).get("weighted", {})
        params = prov.get("parameters", {})

        def mk(name: str, w: dict[str, Any] = weighted) -> float:
            value = w.get(name)
            return math.nan if value is None else float(value) * MILLI_K_PER_K

        rows[key] = {
            "year": int(row.year), "runs": str(row.scenario),
            "identified_from": prov.get("source", {}).get("run_id"),
            "model_version": desc.get("version"),
            "train": _period_text(prov.get("train")),
            "validate": _period_text(prov.get("validate")),
            "horizon_steps": prov.get("horizon_steps"),
            "one_step_nominal_mk": mk("one_step_nominal_k"),
            "one_step_identified_mk": mk("one_step_identified_k"),
            "horizon_nominal_mk": mk("horizon_nominal_k"),
            "horizon_identified_mk": mk("horizon_identified_k"),
            "n_parameters": len(params),
            "n_at_bound": sum(bool(p.get("at_bound")) for p in params.values()),
        }
    return pd.DataFrame(list(rows.values()))


def _period_text(period: Any) -> str:
    if not isinstance(period, dict) or "start_utc" not in period:
        return ""
    start, end = (pd.Timestamp(period[k]) for k in ("start_utc", "end_utc"))
    return f"{start:%Y-%m-%d %H:%M}–{end:%Y-%m-%d %H:%M} UTC"


def _nonzero_share(frame: pd.DataFrame, building: Building) -> float:
    cols = [f"eps_tilde_0_{i}" for i in range(1, building.n_zones + 1)]
    if not len(frame) or not all(c in frame.columns for c in cols):
        return 0.0
    eps = frame[cols].to_numpy(dtype=float)
    return float((np.nan_to_num(np.abs(eps)).max(axis=1) > 0).mean())


# --- rendering ------------------------------------------------------------------------


def markdown_table(df: pd.DataFrame, *, floatfmt: str = ".1f") -> str:
    """A GitHub Markdown table (no tabulate dependency); NaN shows as an en dash."""

    def cell(v: Any) -> str:
        if isinstance(v, float | np.floating):
            return "–" if math.isnan(v) else format(float(v), floatfmt)
        if isinstance(v, pd.Timestamp):
            return v.strftime("%Y-%m-%d %H:%M")
        return str(v).replace("|", "\\|")

    cols = [str(c) for c in df.columns]
    right = [pd.api.types.is_numeric_dtype(df[c]) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |",
             "|" + "|".join("---:" if r else "---" for r in right) + "|"]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |"
              for row in df.itertuples(index=False)]
    return "\n".join(lines)


def summary_pivot(summary: pd.DataFrame) -> pd.DataFrame:
    """Scenarios as rows; ``<year> WMARE`` and ``<year> RMSE`` [10⁻³ K] as columns."""
    years = sorted(summary["year"].unique())
    out = pd.DataFrame({"scenario": sorted(summary["scenario"].unique(), key=_scenario_key)})
    for year in years:
        sub = summary[summary["year"] == year].set_index("scenario")
        out[f"{year} WMARE"] = out["scenario"].map(sub["wmare_mk"])
        out[f"{year} RMSE"] = out["scenario"].map(sub["rmse_mk"])
    return out


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only: no display, safe in services and CI
    import matplotlib.pyplot as plt

    return plt


def plot_monthly(monthly: pd.DataFrame, path: Path) -> Path:
    """Monthly WMARE, RMSE and WMRE [10⁻³ K]: one column of panels per year, a line per scenario."""
    plt = _plt()
    years = sorted(monthly["year"].unique())
    rows = (("wmare_mk", "WMARE [10⁻³ K]"), ("rmse_mk", "RMSE [10⁻³ K]"),
            ("wmre_mk", "WMRE [10⁻³ K]"))
    fig, axes = plt.subplots(len(rows), len(years), figsize=(4.8 * len(years) + 1.5, 8.5),
                             squeeze=False, sharex="col", sharey="row")
    scenarios = sorted(monthly["scenario"].unique(), key=_scenario_key)
    colors = {s: plt.get_cmap("tab10")(i % 10) for i, s in enumerate(scenarios)}
    for j, year in enumerate(years):
        sub = monthly[monthly["year"] == year]
        months = sorted(sub["month"].unique())
        pos = {m: i for i, m in enumerate(months)}
        for i, (col, label) in enumerate(rows):
            ax = axes[i][j]
            for sc in scenarios:
                s = sub[sub["scenario"] == sc].sort_values("month")
                if s.empty:
                    continue
                ax.plot([pos[m] for m in s["month"]], s[col], marker="o", ms=3, lw=1.4,
                        label=sc, color=colors[sc])
            if col == "wmre_mk":
                ax.axhline(0.0, color="0.5", lw=0.8)
            ax.grid(True, alpha=0.3)
            if j == 0:
                ax.set_ylabel(label)
            if i == 0:
                ax.set_title(str(year))
            if i == len(rows) - 1:
                ax.set_xticks(range(len(months)))
                ax.set_xticklabels([m[5:] for m in months])
                ax.set_xlabel("month (local)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    for ax in axes.flat:
        h, lab = ax.get_legend_handles_labels()
        for hh, ll in zip(h, lab, strict=True):
            if ll not in labels:
                handles.append(hh)
                labels.append(ll)
    pairs = sorted(zip(labels, handles, strict=True), key=lambda p: _scenario_key(p[0]))
    fig.legend([h for _, h in pairs], [lab for lab, _ in pairs], loc="center right",
               title="scenario")
    fig.tight_layout(rect=(0, 0, 0.9, 1))
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)
    return path


def plot_ware_boxen(ware: pd.DataFrame, path: Path) -> Path:
    """Letter-value plot (seaborn ``boxenplot``) of WARE [10⁻³ K] per scenario, hue = year."""
    plt = _plt()
    import seaborn as sns

    order = sorted(ware["scenario"].unique(), key=_scenario_key)
    data = ware.assign(year=ware["year"].astype(str))
    fig, ax = plt.subplots(figsize=(1.3 * len(order) + 3, 4.5))
    sns.boxenplot(data=data, x="scenario", y="ware_mk", hue="year", order=order, ax=ax,
                  k_depth="tukey", showfliers=False)
    ax.set_ylabel("WARE [10⁻³ K]")
    ax.set_xlabel("scenario")
    ax.set_ylim(bottom=0)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=FIGURE_DPI)
    plt.close(fig)
    return path


KPI_MD_COLUMNS = {
    "scenario": "scenario", "year": "year", "grid_import_kwh": "import [MWh]",
    "grid_export_kwh": "export [MWh]", "gas_boiler_kwh": "gas boilers [MWh]",
    "gas_chp_kwh": "gas CHP [MWh]", "chp_heat_dumped_kwh": "CHP heat rejected [MWh]",
    "peak_import_kw": "peak import [kW]",
    "energy_cost_eur": "energy cost [k€]", "peak_cost_eur": "peak cost [k€]",
    "total_cost_eur": "total cost [k€]",
}
KWH_PER_MWH = 1000.0
EUR_PER_KEUR = 1000.0


def _kpi_markdown(kpis: pd.DataFrame) -> pd.DataFrame:
    out = kpis[list(KPI_MD_COLUMNS)].copy()
    for c in ("grid_import_kwh", "grid_export_kwh", "gas_boiler_kwh", "gas_chp_kwh",
              "chp_heat_dumped_kwh"):
        out[c] = out[c] / KWH_PER_MWH
    for c in ("energy_cost_eur", "peak_cost_eur", "total_cost_eur"):
        out[c] = out[c] / EUR_PER_KEUR
    return out.rename(columns=KPI_MD_COLUMNS)


def write_study_report(
    runs: pd.DataFrame,
    frames: Mapping[str, pd.DataFrame],
    out_dir: Path | str,
    building: Building,
    *,
    title: str = "resEMS study report",
    source: ErrorSource = "prediction",
    notes: Sequence[str] = (),
) -> StudyReport:
    """Write the report of DESIGN §6 for the given runs into ``out_dir`` (created)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = study_tables(runs, frames, building, source=source)
    files: dict[str, Path] = {}

    def csv(name: str, df: pd.DataFrame, **kw: Any) -> None:
        files[name] = out / name
        df.to_csv(files[name], index=False, float_format="%.6g", **kw)

    def md(name: str, text: str) -> None:
        files[name] = out / name
        files[name].write_text(text + "\n")

    pivot = summary_pivot(t.summary)
    csv("summary.csv", t.summary)
    md("summary.md", markdown_table(pivot))
    csv("monthly_metrics.csv", t.monthly)
    csv("ware_letter_values.csv", t.letter_values)
    csv("ware_steps.csv.gz", t.ware.assign(time_utc=t.ware["time_utc"].astype(str)),
        compression="gzip")
    csv("kpis.csv", t.kpis)
    md("kpis.md", markdown_table(_kpi_markdown(t.kpis)))
    csv("monthly_energy.csv", t.monthly_energy)
    csv("versions.csv", t.versions)
    md("versions.md", markdown_table(t.versions))
    csv("degraded_steps.csv", t.degraded)
    if not t.decomposition.empty:
        csv("decomposition.csv", t.decomposition)
    if not t.identified.empty:
        csv("identified_model.csv", t.identified)
    files["monthly_metrics.png"] = plot_monthly(t.monthly, out / "monthly_metrics.png")
    files["ware_boxen.png"] = plot_ware_boxen(t.ware, out / "ware_boxen.png")

    report = out / "report.md"
    report.write_text(_report_text(title, t, pivot, building, source, notes))
    files["report.md"] = report
    return StudyReport(out_dir=out, report_md=report, files=files, tables=t)


def degraded_steps_text(degraded: pd.DataFrame) -> list[str]:
    """The report's section listing every degraded step (a study's runs have none unless
    they were driven with ``--allow-degraded``)."""
    head = ["## Degraded steps", ""]
    if degraded.empty:
        return [*head, "No degraded steps: every step of every run was controlled as "
                "specified (a study stops at a degraded step unless `--allow-degraded`)."]
    runs = degraded["run_id"].nunique()
    return [*head, f"{len(degraded)} degraded steps in {runs} run(s) (driven with "
            "`--allow-degraded`): these runs differ from undisturbed ones from their first "
            "degraded step on. Flags as the controller recorded them.", "",
            markdown_table(degraded[["run_id", "step", "warmup", "reason"]]), "",
            "Data: [degraded_steps.csv](degraded_steps.csv)."]


def _power_source(kpis: pd.DataFrame) -> str:
    steps = int(kpis["n_steps"].sum()) if len(kpis) else 0
    planned = int(kpis["n_planned_fallback"].sum()) if len(kpis) else 0
    if steps == 0 or planned == steps:
        return "from the controller's planned power (no delivered power was read)"
    if planned == 0:
        return "from the power the plant delivered"
    return (f"from the power the plant delivered ({planned} of {steps} steps, where no "
            "delivery was recorded, from the controller's plan)")


def _decomposition_text(decomposition: pd.DataFrame) -> list[str]:
    """The section on where the tracking error comes from; nothing without SO and SOc."""
    if decomposition.empty:
        return []
    names = {"year": "year", "period": "period", "plant_limits_mk": "plant limits (SOc)",
             "cost_tradeoff_mk": "cost trade-off (SO − SOc)"}
    table = decomposition.rename(columns=lambda c: names.get(
        c, f"estimation {c.removeprefix('estimation_').removesuffix('_mk')} (X − SO)"))
    return [
        "## Where the tracking error comes from",
        "",
        "The tracking RMSE split by its causes, with SO (ε̃ = the true residual, from the "
        "twin's residual oracle: no estimation error) and SOc (the same, monetary weight 0: "
        "no cost trade-off either): plant limits = RMSE(SOc), what the plant cannot track "
        "even knowing its residual and ignoring cost; cost trade-off = RMSE(SO) − RMSE(SOc), "
        "what the OCP gives up for euros; estimation error of X = RMSE(X) − RMSE(SO). Per "
        "evaluation year, the full period first, then each local month. In 10⁻³ K.",
        "",
        markdown_table(table),
        "",
        "Data: [decomposition.csv](decomposition.csv).",
        "",
    ]


def _identified_text(identified: pd.DataFrame) -> list[str]:
    """The section on the identified controller models; nothing without S0i/S1i runs."""
    if identified.empty:
        return []
    table = identified.assign(at_bound=[f"{a} of {n}" for a, n in zip(
        identified["n_at_bound"], identified["n_parameters"], strict=True)])
    table = table[["year", "runs", "identified_from", "horizon_steps", "one_step_nominal_mk",
                   "one_step_identified_mk", "horizon_nominal_mk", "horizon_identified_mk",
                   "at_bound"]]
    names = {"identified_from": "identified from", "horizon_steps": "H",
             "one_step_nominal_mk": "1-step nominal", "one_step_identified_mk":
             "1-step identified", "horizon_nominal_mk": "H-step nominal",
             "horizon_identified_mk": "H-step identified", "at_bound": "parameters at a bound"}
    periods = "; ".join(f"{r.year}: trained {r.train}, validated {r.validate}"
                        for r in identified.itertuples(index=False))
    return [
        "## Identified model",
        "",
        "The S0i and S1i runs (S0 and S1 of the table above) control the same twin with a "
        "controller model whose gray-box parameters (C, H_air, H_ground, β, the servers' mean "
        "heat) were identified from the S0 run of the year before (`services.orchestrator.run.identify`: bounded "
        "least squares on one-step residuals, refined on the H-step simulation error), trained "
        "on the first 75 % of its evaluated period and validated on the last 25 %. Their "
        "residuals, and so their estimators' targets, are the identified model's. Validation "
        "RMSE, C-weighted over all zones (w_i = C_i / Σ C_j of the nominal description), "
        "nominal against identified parameters, one step and H steps ahead (every lead time "
        "1..H pooled), in 10⁻³ K; a parameter at a bound could not be pinned within 0.2–5 × "
        f"its nominal value. Periods: {periods}.",
        "",
        markdown_table(table.rename(columns=names)),
        "",
        "Data: [identified_model.csv](identified_model.csv); the descriptions themselves are in "
        "the runs' config (`model_building`) and `<data dir>/buildings/`.",
        "",
    ]


def _report_text(title: str, t: StudyTables, pivot: pd.DataFrame, building: Building,
                 source: ErrorSource, notes: Sequence[str]) -> str:
    error_def = {
        "prediction": "r(k) = x(k+1) − x̂(1|k), the measured state minus the compensated "
                      "one-step prediction the controller made (DESIGN §6)",
        "residual": "r(k) = ε(k) − ε̃(0|k), the recorded residual (delivered inputs) minus "
                    "its estimate",
    }[source]
    codes = sorted({str(v) for v in t.versions.get("code_version", pd.Series(dtype=str))})
    datasets = sorted({str(v) for v in t.versions.get("dataset", pd.Series(dtype=str))})
    monthly_pivot = t.monthly.pivot_table(index="month", columns="scenario",
                                          values="wmare_mk").reset_index()
    monthly_pivot.columns.name = None
    parts = [
        f"# {title}",
        "",
        f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')} from {len(t.summary)} "
        f"runs. Building `{building.name}` {building.version} (fingerprint "
        f"`{building.fingerprint()}`); data sets: {', '.join(datasets) or 'n/a'}; code "
        f"versions: {', '.join(codes) or 'n/a'}. Per-run versions, estimator model versions and "
        "degradation counts are in [versions](#versions).",
        "",
        *[f"> {n}\n" for n in notes],
        "## Prediction error and tracking",
        "",
        f"WARE(k) = Σ_i w_i |r_i(k)| with w_i = C_i / Σ_j C_j over all {building.n_zones} "
        f"zones and {error_def}; WMARE is its mean over the evaluated steps, WMRE the mean of "
        "the signed Σ_i w_i r_i(k); RMSE = Σ_i w_b,i sqrt(mean_k (θ_i(k) − "
        f"{building.ocp.theta_set_degc:g})²) over the building zones. Warm-up steps are "
        "excluded; months are local calendar months "
        f"({building.site.timezone}). All in 10⁻³ K.",
        "",
        "### Full period",
        "",
        markdown_table(pivot),
        "",
        "Data: [summary.csv](summary.csv) (also WMRE and step counts).",
        "",
        "### Monthly",
        "",
        "![monthly WMARE, RMSE and WMRE](monthly_metrics.png)",
        "",
        "Monthly WMARE [10⁻³ K]:",
        "",
        markdown_table(monthly_pivot),
        "",
        "Data: [monthly_metrics.csv](monthly_metrics.csv).",
        "",
        "### WARE distribution",
        "",
        "![letter-value plot of WARE per scenario](ware_boxen.png)",
        "",
        "Data: [ware_letter_values.csv](ware_letter_values.csv) (letter values per run), "
        "[ware_steps.csv.gz](ware_steps.csv.gz) (every step).",
        "",
        *_decomposition_text(t.decomposition),
        *_identified_text(t.identified),
        "## Energy and cost",
        "",
        f"Per run over the evaluated steps, {_power_source(t.kpis)}: grid import and export, "
        "gas for boilers (Q_rad/η_boiler) "
        "and CHP (P_chp/η_chp,el), the largest import, and cost with the building's prices "
        f"(gas {building.prices.c_gas_eur_per_kwh:g} €/kWh, import "
        f"{building.prices.c_buy_eur_per_kwh:g} €/kWh, export "
        f"{building.prices.c_sell_eur_per_kwh:g} €/kWh, peak "
        f"{building.prices.c_peak_eur_per_kw:g} €/kW per local calendar month).",
        "",
        markdown_table(_kpi_markdown(t.kpis)),
        "",
        "Data: [kpis.csv](kpis.csv), [monthly_energy.csv](monthly_energy.csv).",
        "",
        "## Versions",
        "",
        markdown_table(t.versions, floatfmt=".3f"),
        "",
        "Data: [versions.csv](versions.csv).",
        "",
        *degraded_steps_text(t.degraded),
        "",
    ]
    return "\n".join(parts)
