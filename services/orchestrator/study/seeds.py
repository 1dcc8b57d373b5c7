"""The study over several seeds (issue 15): means and confidence intervals, paired differences.

Every number of the one-seed report comes from one data set and one noise realisation; this
module says how far it moves when both change. Input: per seed, the runs table and step
frames of that seed's study (what :func:`services.orchestrator.study.report.write_study_report`
takes). Output tables, all in 10⁻³ K:

``seed_summary``
    per scenario, year, period (``full`` or a local month ``YYYY-MM``) and metric
    (``wmare``, ``rmse``): the number of seeds, their mean and standard deviation, and the
    95 % confidence interval of the mean, Student's t with n − 1 degrees of freedom (none
    for one seed).
``paired_differences``
    for each pair (A, B) of :data:`DEFAULT_PAIRS` present, each year and period and metric:
    the mean over seeds of metric(A) − metric(B), the paired t interval over seeds and a
    **two-stage bootstrap** interval: resample the seeds with replacement, then, within each
    drawn seed, the period's days with replacement — the same days for A and B, which ran on
    the same boundary data — and recompute both metrics on the drawn days. A difference is
    ``significant`` when its bootstrap interval excludes 0. The day is the resampling block
    because a day's errors hang together (occupancy, sun, the plan); the bootstrap seed is
    configured, so the intervals are the same on every run.

The metrics are recomputed from per-day sufficient statistics (the sum of WARE(k) and its
step count; per building zone the sum of (θ_i − θ_set)² and its step count), which reproduce
:func:`services.orchestrator.study.metrics.run_metrics` and ``monthly_metrics`` exactly when every
day is drawn once.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from services.orchestrator.study import metrics
from services.orchestrator.study.metrics import FULL_PERIOD, MONTH, ErrorSource
from services.orchestrator.study.report import MILLI_K_PER_K, markdown_table
from shared.building import Building
from shared.errors import InvalidInput
from shared.step_frame import normalize_step_frame, zone_matrix

DEFAULT_PAIRS: tuple[tuple[str, str], ...] = (("S1", "S2"), ("S3", "S2"), ("S4", "S2"),
                                              ("S5", "S2"))
"""The comparisons of issue 15: every scenario against S2 (retrained monthly on all data)."""
METRICS = ("wmare", "rmse")
CONFIDENCE = 0.95
DAY = "day"


@dataclass(frozen=True)
class BootstrapConfig:
    resamples: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.resamples < 100:
            raise InvalidInput("the bootstrap needs at least 100 resamples", field="resamples")


# --- per-day sufficient statistics ----------------------------------------------------


def day_sums(frame: pd.DataFrame, building: Building, *,
             source: ErrorSource = "prediction") -> pd.DataFrame:
    """Per local calendar day of the evaluated steps: ``ware_sum_k`` and ``n_error_steps``
    (the WARE(k) of that day's steps k), per building zone ``sse_<i>`` = Σ (θ_i − θ_set)²
    [K²] and ``n_steps``; indexed by ``day`` (``YYYY-MM-DD``), with its ``month``."""
    frame = normalize_step_frame(frame, building)
    tz = building.site.timezone
    wf = metrics.ware_frame(frame, building, source=source)
    err = pd.DataFrame({DAY: _local_day(wf["time_utc"], tz), "ware": wf["ware_k"].to_numpy()})
    err_sums = err.groupby(DAY)["ware"].agg(ware_sum_k="sum", n_error_steps="size")
    evaluated = frame.loc[~frame["warmup"].astype(bool)]
    theta = zone_matrix(evaluated, "theta_degc", building.n_zones)[:, building.building_idx]
    dev2 = (theta - building.ocp.theta_set_degc) ** 2
    sse_cols = [f"sse_{i + 1}" for i in range(dev2.shape[1])]
    track = pd.DataFrame(dev2, columns=sse_cols)
    track[DAY] = _local_day(evaluated["time_utc"], tz)
    track_sums = track.groupby(DAY).agg(**{c: (c, "sum") for c in sse_cols},
                                        n_steps=(sse_cols[0], "size"))
    out = track_sums.join(err_sums, how="outer").sort_index()
    out[["n_error_steps", "n_steps"]] = out[["n_error_steps", "n_steps"]].fillna(0).astype(int)
    out = out.fillna(0.0)
    out[MONTH] = [d[:7] for d in out.index]
    out.index.name = DAY
    return out[["ware_sum_k", "n_error_steps", *sse_cols, "n_steps", MONTH]]


def _local_day(time_utc: pd.Series, timezone: str) -> np.ndarray:
    local = pd.to_datetime(time_utc, utc=True).dt.tz_convert(timezone)
    return local.dt.strftime("%Y-%m-%d").to_numpy()


def metrics_from_counts(sums: pd.DataFrame, counts: np.ndarray,
                        weights: np.ndarray) -> dict[str, np.ndarray]:
    """WMARE and RMSE [K] of the days drawn ``counts`` times (shape (..., n_days)), from
    :func:`day_sums` rows; ``weights`` are the building zones' comfort weights."""
    sse_cols = [c for c in sums.columns if c.startswith("sse_")]
    c = np.asarray(counts, float)
    n_err = c @ sums["n_error_steps"].to_numpy(float)
    n = c @ sums["n_steps"].to_numpy(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        wmare = (c @ sums["ware_sum_k"].to_numpy(float)) / n_err
        mse = (c @ sums[sse_cols].to_numpy(float)) / n[..., None]
    return {"wmare": wmare, "rmse": np.sqrt(mse) @ np.asarray(weights, float)}


# --- the tables -------------------------------------------------------------------------


@dataclass
class SeedTables:
    per_seed: pd.DataFrame          # seed, scenario, year, period, metric, value_mk
    summary: pd.DataFrame           # mean and t interval over seeds
    differences: pd.DataFrame       # paired differences with bootstrap intervals


def study_day_sums(runs: pd.DataFrame, frames: Mapping[str, pd.DataFrame], building: Building,
                   *, source: ErrorSource = "prediction") -> dict[tuple[str, int], pd.DataFrame]:
    """:func:`day_sums` of every run of one seed's study, by (scenario, year)."""
    out: dict[tuple[str, int], pd.DataFrame] = {}
    for row in runs.itertuples(index=False):
        key = (str(row.scenario), int(row.year))
        if key in out:
            raise InvalidInput(f"more than one {row.scenario} {row.year} run")
        if row.run_id not in frames:
            raise InvalidInput(f"no step frame for run {row.run_id!r}")
        out[key] = day_sums(frames[row.run_id], building, source=source)
    return out


def seed_tables(
    studies: Mapping[int, Mapping[tuple[str, int], pd.DataFrame]],
    building: Building,
    *,
    pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS,
    bootstrap: BootstrapConfig = BootstrapConfig(),
) -> SeedTables:
    """``studies[seed]``: that seed's :func:`study_day_sums`."""
    if not studies:
        raise InvalidInput("no seeds")
    sums = {(int(seed), scenario, year): table
            for seed, by_run in sorted(studies.items())
            for (scenario, year), table in by_run.items()}
    weights = np.asarray(building.comfort_weights, float)
    per_seed = _per_seed_values(sums, weights)
    return SeedTables(per_seed=per_seed, summary=summarize_over_seeds(per_seed),
                      differences=paired_differences(sums, weights, pairs, bootstrap))


def _periods(day_table: pd.DataFrame) -> list[tuple[str, np.ndarray]]:
    months = day_table[MONTH].to_numpy()
    return [(FULL_PERIOD, np.ones(len(day_table), bool)),
            *((m, months == m) for m in sorted(set(months)))]


def _per_seed_values(sums: Mapping[tuple[int, str, int], pd.DataFrame],
                     weights: np.ndarray) -> pd.DataFrame:
    rows = []
    for (seed, scenario, year), table in sums.items():
        for period, mask in _periods(table):
            values = metrics_from_counts(table, mask.astype(float), weights)
            for name in METRICS:
                rows.append({"seed": seed, "scenario": scenario, "year": year,
                             "period": period, "metric": name,
                             "value_mk": float(values[name]) * MILLI_K_PER_K})
    return pd.DataFrame(rows)


def t_interval(values: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Student's t interval of the mean of ``values``; NaN with fewer than two values."""
    v = np.asarray(values, float)
    if v.size < 2:
        return (float("nan"), float("nan"))
    half = stats.t.ppf(0.5 + confidence / 2, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)
    return (float(v.mean() - half), float(v.mean() + half))


def summarize_over_seeds(per_seed: pd.DataFrame) -> pd.DataFrame:
    """Mean, standard deviation and 95 % t interval over seeds per scenario, year, period
    and metric."""
    rows = []
    for (scenario, year, period, name), g in per_seed.groupby(
            ["scenario", "year", "period", "metric"], sort=False):
        v = g["value_mk"].to_numpy(float)
        low, high = t_interval(v)
        rows.append({"scenario": scenario, "year": year, "period": period, "metric": name,
                     "n_seeds": int(v.size), "mean_mk": float(v.mean()),
                     "sd_mk": float(v.std(ddof=1)) if v.size > 1 else float("nan"),
                     "ci_low_mk": low, "ci_high_mk": high})
    return _ordered(pd.DataFrame(rows))


def paired_differences(
    sums: Mapping[tuple[int, str, int], pd.DataFrame],
    weights: np.ndarray,
    pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS,
    bootstrap: BootstrapConfig = BootstrapConfig(),
) -> pd.DataFrame:
    """metric(A) − metric(B) per pair, year, period and metric, with the paired t interval
    over seeds and the two-stage bootstrap interval (module docstring)."""
    rows = []
    years = sorted({y for (_, _, y) in sums})
    for a, b in pairs:
        for year in years:
            seeds = sorted(s for (s, sc, y) in sums if sc == a and y == year
                           and (s, b, year) in sums)
            if not seeds:
                continue
            aligned = [_aligned(sums[(s, a, year)], sums[(s, b, year)]) for s in seeds]
            for period, _ in _periods(aligned[0][0]):
                masks = [(ta[MONTH] == period).to_numpy() if period != FULL_PERIOD
                         else np.ones(len(ta), bool) for ta, _ in aligned]
                parts = [(ta.loc[m], tb.loc[m]) for (ta, tb), m in zip(aligned, masks, strict=True)]
                if any(len(ta) == 0 for ta, _ in parts):
                    continue
                rng = np.random.default_rng([bootstrap.seed, zlib.crc32(
                    f"{a}|{b}|{year}|{period}".encode())])
                draws = _bootstrap(parts, weights, bootstrap.resamples, rng)
                for name in METRICS:
                    d = np.array([_metric(ta, weights, name) - _metric(tb, weights, name)
                                  for ta, tb in parts]) * MILLI_K_PER_K
                    boot = draws[name] * MILLI_K_PER_K
                    t_low, t_high = t_interval(d)
                    low, high = np.quantile(boot, [(1 - CONFIDENCE) / 2, (1 + CONFIDENCE) / 2])
                    p = 2.0 * min(float(np.mean(boot <= 0)), float(np.mean(boot >= 0)))
                    rows.append({"a": a, "b": b, "year": year, "period": period,
                                 "metric": name, "n_seeds": len(seeds),
                                 "mean_diff_mk": float(d.mean()),
                                 "t_low_mk": t_low, "t_high_mk": t_high,
                                 "boot_low_mk": float(low), "boot_high_mk": float(high),
                                 "boot_p": min(p, 1.0),
                                 "significant": bool(low > 0 or high < 0)})
    return pd.DataFrame(rows, columns=["a", "b", "year", "period", "metric", "n_seeds",
                                       "mean_diff_mk", "t_low_mk", "t_high_mk", "boot_low_mk",
                                       "boot_high_mk", "boot_p", "significant"])


def _aligned(ta: pd.DataFrame, tb: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The days both runs have (they share a period, so normally all of them)."""
    days = ta.index.intersection(tb.index)
    return ta.loc[days], tb.loc[days]


def _metric(table: pd.DataFrame, weights: np.ndarray, name: str) -> float:
    return float(metrics_from_counts(table, np.ones(len(table)), weights)[name])


def _bootstrap(parts: Sequence[tuple[pd.DataFrame, pd.DataFrame]], weights: np.ndarray,
               resamples: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``resamples`` draws of the mean over seeds of metric(A) − metric(B): seeds drawn with
    replacement, then days within each drawn seed."""
    n_seeds = len(parts)
    seed_draws = rng.integers(0, n_seeds, size=(resamples, n_seeds))
    total = {name: np.zeros(resamples) for name in METRICS}
    for j in range(n_seeds):
        diff = {name: np.empty(resamples) for name in METRICS}
        for s, (ta, tb) in enumerate(parts):
            rows = np.flatnonzero(seed_draws[:, j] == s)
            if rows.size == 0:
                continue
            n_days = len(ta)
            counts = np.zeros((rows.size, n_days))
            picks = rng.integers(0, n_days, size=(rows.size, n_days))
            np.add.at(counts, (np.repeat(np.arange(rows.size), n_days), picks.ravel()), 1.0)
            ma = metrics_from_counts(ta, counts, weights)
            mb = metrics_from_counts(tb, counts, weights)
            for name in METRICS:
                diff[name][rows] = ma[name] - mb[name]
        for name in METRICS:
            total[name] += diff[name]
    return {name: v / n_seeds for name, v in total.items()}


def _ordered(df: pd.DataFrame) -> pd.DataFrame:
    if df.empty:
        return df
    key = df["scenario"].map(metrics.scenario_order)
    full_first = df["period"] != FULL_PERIOD
    return (df.assign(_k=key, _m=full_first)
            .sort_values(["_k", "year", "_m", "period", "metric"], kind="stable")
            .drop(columns=["_k", "_m"]).reset_index(drop=True))


# --- the report -------------------------------------------------------------------------


def write_seeds_report(tables: SeedTables, out_dir: Path, *, title: str, seeds: Sequence[int],
                       seed_reports: Mapping[int, Path], notes: Sequence[str] = ()) -> Path:
    """``report.md``, ``seed_summary.csv``, ``paired_differences.csv`` and
    ``per_seed.csv`` in ``out_dir``; returns the report's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tables.per_seed.to_csv(out_dir / "per_seed.csv", index=False, float_format="%.6g")
    tables.summary.to_csv(out_dir / "seed_summary.csv", index=False, float_format="%.6g")
    tables.differences.to_csv(out_dir / "paired_differences.csv", index=False,
                              float_format="%.6g")
    full = tables.summary.loc[tables.summary["period"] == FULL_PERIOD]
    lines = [f"# {title}", "",
             f"Seeds {', '.join(str(s) for s in seeds)}: each seed's data set "
             "(weather resampling, occupancy, loads) and its sensor noise and training draws. "
             "One report per seed: " + ", ".join(
                 f"[{s}]({p.relative_to(out_dir).as_posix()}/report.md)"
                 for s, p in sorted(seed_reports.items())) + ".", ""]
    lines += [f"> {n}" for n in notes] + ([""] if notes else [])
    lines += ["## Mean over seeds and 95 % confidence interval (full period)", "",
              "Student's t interval of the mean over seeds, 10⁻³ K.", "",
              markdown_table(_summary_markdown(full)), "",
              "Per month: [seed_summary.csv](seed_summary.csv); every seed's values: "
              "[per_seed.csv](per_seed.csv).", ""]
    diffs = tables.differences
    if not diffs.empty:
        lines += ["## Paired differences between scenarios", "",
                  "metric(A) − metric(B) per seed, averaged over seeds; 95 % intervals from the "
                  "paired t over seeds and from a two-stage bootstrap (seeds, then days within "
                  "a seed, the same days for A and B); *significant*: the bootstrap interval "
                  "excludes 0. Negative: A is better.", "",
                  markdown_table(_difference_markdown(
                      diffs.loc[diffs["period"] == FULL_PERIOD])), ""]
        monthly = diffs.loc[(diffs["period"] != FULL_PERIOD) & (diffs["metric"] == "rmse")]
        if not monthly.empty:
            share = monthly.groupby(["a", "b"], sort=False)["significant"].agg(["sum", "size"])
            lines += ["Monthly tracking RMSE differences significant (of the months): "
                      + "; ".join(f"{a} − {b}: {int(r['sum'])} of {int(r['size'])}"
                                  for (a, b), r in share.iterrows())
                      + ". All months: [paired_differences.csv](paired_differences.csv).", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _summary_markdown(full: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (scenario, year), g in full.groupby(["scenario", "year"], sort=False):
        row: dict[str, object] = {"scenario": scenario, "year": year}
        for r in g.itertuples(index=False):
            label = "WMARE" if r.metric == "wmare" else "RMSE"
            row[f"{label} mean"] = f"{r.mean_mk:.1f}"
            row[f"{label} 95 % CI"] = ("–" if np.isnan(r.ci_low_mk)
                                       else f"[{r.ci_low_mk:.1f}, {r.ci_high_mk:.1f}]")
        row["seeds"] = int(g["n_seeds"].iloc[0])
        rows.append(row)
    return pd.DataFrame(rows)


def _difference_markdown(diffs: pd.DataFrame) -> pd.DataFrame:
    def ci(low: float, high: float) -> str:
        return "–" if np.isnan(low) else f"[{low:.1f}, {high:.1f}]"

    return pd.DataFrame([{
        "A − B": f"{r.a} − {r.b}", "year": r.year,
        "metric": "WMARE" if r.metric == "wmare" else "RMSE",
        "mean": f"{r.mean_diff_mk:.1f}", "paired t": ci(r.t_low_mk, r.t_high_mk),
        "bootstrap": ci(r.boot_low_mk, r.boot_high_mk),
        "significant": "yes" if r.significant else "no", "seeds": r.n_seeds,
    } for r in diffs.itertuples(index=False)])
