"""The study over several seeds: per-day sums, t intervals, the two-stage bootstrap."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import typer

from services.orchestrator.cli.run_cli import parse_seeds, study_dir_name
from services.orchestrator.study import metrics
from services.orchestrator.study.report import runs_table, study_tables
from services.orchestrator.study.seeds import (
    BootstrapConfig,
    _bootstrap,
    day_sums,
    metrics_from_counts,
    seed_tables,
    study_day_sums,
    t_interval,
    write_seeds_report,
)
from shared.building import Building

# 7 warm-up days from 18 December, then 18 days evaluated across the month boundary
START = "2022-12-18 00:00"
N_STEPS = 336 + 48 * 18


def test_day_sums_reproduce_the_report_metrics(building: Building,
                                               run_frame: Callable[..., pd.DataFrame]) -> None:
    frame = run_frame(start_local=START, n_steps=N_STEPS, seed=3)
    sums = day_sums(frame, building)
    assert sums["n_steps"].sum() == N_STEPS - 336
    w = np.asarray(building.comfort_weights)
    whole = metrics_from_counts(sums, np.ones(len(sums)), w)
    ref = metrics.run_metrics(frame, building)
    assert whole["wmare"] == pytest.approx(ref["wmare_k"], rel=1e-12)
    assert whole["rmse"] == pytest.approx(ref["rmse_k"], rel=1e-12)
    monthly = metrics.monthly_metrics(frame, building)
    assert sorted(set(sums["month"])) == list(monthly.index) == ["2022-12", "2023-01"]
    for month, row in monthly.iterrows():
        m = metrics_from_counts(sums, (sums["month"] == month).to_numpy(float), w)
        assert m["wmare"] == pytest.approx(row["wmare_k"], rel=1e-12)
        assert m["rmse"] == pytest.approx(row["rmse_k"], rel=1e-12)
    # a day drawn twice counts twice: the same as the frame with that day's steps repeated
    counts = np.ones(len(sums))
    counts[2] = 2.0
    day = sums.index[2]
    local_day = pd.to_datetime(frame["time_utc"], utc=True).dt.tz_convert(
        building.site.timezone).dt.strftime("%Y-%m-%d")
    evaluated = frame.loc[~frame["warmup"]]
    theta = evaluated[[f"theta_degc_{i + 1}" for i in building.building_idx]].to_numpy()
    theta = np.vstack([theta, theta[(local_day[~frame["warmup"]] == day).to_numpy()]])
    assert metrics_from_counts(sums, counts, w)["rmse"] == pytest.approx(
        metrics.tracking_rmse(theta, w, building.ocp.theta_set_degc), rel=1e-12)


def test_t_interval_by_hand() -> None:
    # mean 2, s = 1, n = 3: t(0.975, 2) = 4.302652729696143 (tables), half width t·s/√3
    low, high = t_interval(np.array([1.0, 2.0, 3.0]))
    half = 4.302652729696143 / np.sqrt(3)
    assert (low, high) == pytest.approx((2 - half, 2 + half), rel=1e-9)
    assert all(np.isnan(t_interval(np.array([5.0]))))


def _studies(building: Building, run_frame: Callable[..., pd.DataFrame], seeds: list[int],
             scale_a: float) -> tuple[dict[int, dict[tuple[str, int], pd.DataFrame]],
                                      dict[int, tuple[pd.DataFrame, dict[str, pd.DataFrame]]]]:
    sums, raw = {}, {}
    for s in seeds:
        frames = {f"S1-{s}": run_frame(start_local=START, n_steps=N_STEPS, seed=100 + s,
                                        error_scale_k=scale_a),
                  f"S2-{s}": run_frame(start_local=START, n_steps=N_STEPS, seed=100 + s,
                                        error_scale_k=0.05)}
        runs = runs_table([{"run_id": f"S{n}-{s}", "scenario": f"S{n}", "year": 2023}
                           for n in (1, 2)])
        sums[s] = study_day_sums(runs, frames, building)
        raw[s] = (runs, frames)
    return sums, raw


def test_per_seed_values_and_summary_match_the_one_seed_report(
        building: Building, run_frame: Callable[..., pd.DataFrame]) -> None:
    sums, raw = _studies(building, run_frame, [1, 2, 3], scale_a=0.08)
    tables = seed_tables(sums, building, bootstrap=BootstrapConfig(resamples=200))
    full = tables.per_seed.loc[tables.per_seed["period"] == "full"]
    for s, (runs, frames) in raw.items():
        one = study_tables(runs, frames, building).summary.set_index("scenario")
        mine = full.loc[full["seed"] == s].set_index(["scenario", "metric"])["value_mk"]
        for sc in ("S1", "S2"):
            assert mine[(sc, "wmare")] == pytest.approx(one.at[sc, "wmare_mk"], rel=1e-12)
            assert mine[(sc, "rmse")] == pytest.approx(one.at[sc, "rmse_mk"], rel=1e-12)
    row = tables.summary.query("scenario == 'S1' and period == 'full' and metric == 'wmare'")
    values = full.query("scenario == 'S1' and metric == 'wmare'")["value_mk"].to_numpy()
    assert row["n_seeds"].item() == 3
    assert row["mean_mk"].item() == pytest.approx(values.mean())
    assert (row["ci_low_mk"].item(), row["ci_high_mk"].item()) == pytest.approx(
        t_interval(values))


def test_a_real_difference_is_significant_and_none_is_not(
        building: Building, run_frame: Callable[..., pd.DataFrame]) -> None:
    # S1's remaining error is 1.6 times S2's on the same θ path: WMARE(S1) − WMARE(S2) > 0
    sums, _ = _studies(building, run_frame, [1, 2, 3], scale_a=0.08)
    d = seed_tables(sums, building, pairs=[("S1", "S2")],
                    bootstrap=BootstrapConfig(resamples=500)).differences
    wmare = d.query("period == 'full' and metric == 'wmare'").iloc[0]
    assert wmare["mean_diff_mk"] == pytest.approx((0.08 - 0.05) * np.sqrt(2 / np.pi) * 1000, rel=0.05)
    assert wmare["boot_low_mk"] > 0 and wmare["significant"]
    assert wmare["boot_p"] < 0.01
    # the θ paths are the same, so the tracking RMSE does not differ at all
    rmse = d.query("period == 'full' and metric == 'rmse'").iloc[0]
    assert rmse["mean_diff_mk"] == 0 and rmse["boot_low_mk"] == rmse["boot_high_mk"] == 0
    assert not rmse["significant"]
    assert set(d["period"]) == {"full", "2022-12", "2023-01"}


def test_the_day_bootstrap_spread_matches_the_analytic_standard_error(
        building: Building, run_frame: Callable[..., pd.DataFrame]) -> None:
    """One seed, WMARE: every day has the same step count, so the difference of the means is
    the mean of the daily differences, whose bootstrap standard error is sd(days)·√((D−1)/D²)."""
    frames = [run_frame(n_steps=336 + 48 * 120, seed=7, error_scale_k=s) for s in (0.08, 0.05)]
    a, b = (day_sums(f, building) for f in frames)
    a, b = a.iloc[1:-1], b.iloc[1:-1]   # whole days only
    daily = (a["ware_sum_k"] / a["n_error_steps"] - b["ware_sum_k"] / b["n_error_steps"])
    n_days = len(daily)
    expected_se = daily.std(ddof=0) / np.sqrt(n_days)
    draws = _bootstrap([(a, b)], np.asarray(building.comfort_weights), 4000,
                       np.random.default_rng(0))["wmare"]
    assert draws.mean() == pytest.approx(daily.mean(), rel=0.02)
    assert draws.std() == pytest.approx(expected_se, rel=0.08)


def test_the_bootstrap_is_seeded(building: Building,
                                 run_frame: Callable[..., pd.DataFrame]) -> None:
    sums, _ = _studies(building, run_frame, [1, 2], scale_a=0.06)
    def run(seed: int) -> pd.DataFrame:
        return seed_tables(sums, building, pairs=[("S1", "S2")],
                           bootstrap=BootstrapConfig(resamples=200, seed=seed)).differences
    pd.testing.assert_frame_equal(run(0), run(0))
    assert not run(0)["boot_low_mk"].equals(run(1)["boot_low_mk"])


def test_the_report_files(tmp_path: Path, building: Building,
                          run_frame: Callable[..., pd.DataFrame]) -> None:
    sums, _ = _studies(building, run_frame, [1, 2], scale_a=0.08)
    tables = seed_tables(sums, building, bootstrap=BootstrapConfig(resamples=200))
    for s in (1, 2):
        (tmp_path / f"seed-{s}").mkdir()
    path = write_seeds_report(tables, tmp_path, title="t", seeds=[1, 2],
                              seed_reports={s: tmp_path / f"seed-{s}" for s in (1, 2)})
    text = path.read_text()
    assert "[1](seed-1/report.md)" in text and "S1 − S2" in text
    assert "Monthly tracking RMSE differences significant (of the months): S1 − S2: 0 of 2" in text
    for name in ("seed_summary.csv", "paired_differences.csv", "per_seed.csv"):
        assert len(pd.read_csv(tmp_path / name)) > 0


def test_seeds_flag() -> None:
    assert parse_seeds("42,43, 44") == [42, 43, 44]
    for bad in ("42,x", "", "42,42", "-1"):
        with pytest.raises(typer.BadParameter):
            parse_seeds(bad)
    assert study_dir_name(True, "synthetic-seed42") == "study-quick"
    with pytest.raises(Exception, match="at least 100"):
        BootstrapConfig(resamples=10)
