"""The study report from synthetic runs: files, numbers that match the metrics, figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose
from orchestrator_synthetic import make_run_frame

from services.orchestrator.study import metrics, report
from shared.building import Building
from shared.errors import InvalidInput

PLAN = [("S0", 2022, 0.08, 0.0), ("S0", 2023, 0.08, 0.01), ("S1", 2023, 0.05, 0.0),
        ("S4", 2023, 0.03, -0.005)]
N_STEPS = 2_000


@pytest.fixture(scope="module")
def study(building: Building) -> tuple[pd.DataFrame, dict[str, pd.DataFrame]]:
    runs, frames = [], {}
    for i, (sc, year, scale, bias) in enumerate(PLAN):
        run_id = f"{sc}-{year}"
        runs.append({"run_id": run_id, "scenario": sc, "year": year,
                     "dataset": "synthetic-seed42", "code_version": "0.1.0",
                     "building_fingerprint": building.fingerprint(), "status": "finished"})
        # from 25 Dec: the warm-up week, then January and the first days of February
        frames[run_id] = make_run_frame(building, start_local=f"{year - 1}-12-25 00:00",
                                        n_steps=N_STEPS, seed=i, error_scale_k=scale, bias_k=bias)
    return pd.DataFrame(runs), frames


@pytest.fixture(scope="module")
def written(study, building, tmp_path_factory) -> report.StudyReport:
    runs, frames = study
    out = tmp_path_factory.mktemp("report")
    return report.write_study_report(runs, frames, out, building, notes=["synthetic test data"])


def test_files_are_written(written: report.StudyReport) -> None:
    for name in ("report.md", "summary.csv", "summary.md", "monthly_metrics.csv",
                 "monthly_metrics.png", "ware_letter_values.csv", "ware_steps.csv.gz",
                 "ware_boxen.png", "kpis.csv", "kpis.md", "monthly_energy.csv", "versions.csv"):
        path = written.out_dir / name
        assert path.exists() and path.stat().st_size > 0, name
    for png in ("monthly_metrics.png", "ware_boxen.png"):
        assert (written.out_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = written.report_md.read_text()
    assert "![monthly WMARE, RMSE and WMRE](monthly_metrics.png)" in text
    assert "synthetic test data" in text and "synthetic-seed42" in text


def test_summary_matches_the_metrics(written, study, building) -> None:
    _, frames = study
    summary = pd.read_csv(written.out_dir / "summary.csv")
    for run_id, frame in frames.items():
        m = metrics.run_metrics(frame, building)
        row = summary[summary["run_id"] == run_id].iloc[0]
        assert row["wmare_mk"] == pytest.approx(1000 * m["wmare_k"], rel=1e-5)
        assert row["rmse_mk"] == pytest.approx(1000 * m["rmse_k"], rel=1e-5)
        # N_STEPS − 336 warm-up steps; the last step has no successor
        assert row["n_steps"] == N_STEPS - 336 and row["n_error_steps"] == N_STEPS - 336 - 1
    # an independent check of the scale: r ~ N(bias, σ²) per zone → E|Σ w r| ≤ WMARE ≈ σ√(2/π)
    s1 = summary.set_index("run_id").loc["S1-2023"]
    assert s1["wmare_mk"] == pytest.approx(50 * np.sqrt(2 / np.pi), rel=0.05)
    assert s1["wmre_mk"] == pytest.approx(0.0, abs=3.0)
    s0 = summary.set_index("run_id").loc["S0-2023"]
    assert s0["wmre_mk"] == pytest.approx(10.0, abs=3.0)
    md = (written.out_dir / "summary.md").read_text()
    assert md.splitlines()[0] == "| scenario | 2022 WMARE | 2022 RMSE | 2023 WMARE | 2023 RMSE |"
    assert "| S1 | – | – |" in md  # no S1 run for 2022


def test_monthly_csv_and_ware(written, study, building) -> None:
    _, frames = study
    monthly = pd.read_csv(written.out_dir / "monthly_metrics.csv")
    sub = monthly[monthly["run_id"] == "S4-2023"].set_index("month")
    assert list(sub.index) == ["2023-01", "2023-02"]
    ref = metrics.monthly_metrics(frames["S4-2023"], building)
    assert_allclose(sub["wmare_mk"], 1000 * ref["wmare_k"], rtol=1e-5)
    assert_allclose(sub["rmse_mk"], 1000 * ref["rmse_k"], rtol=1e-5)
    steps = pd.read_csv(written.out_dir / "ware_steps.csv.gz")
    assert len(steps) == 4 * (N_STEPS - 336 - 1)
    letters = pd.read_csv(written.out_dir / "ware_letter_values.csv").set_index("run_id")
    one = steps[steps["run_id"] == "S1-2023"]["ware_mk"]
    assert letters.loc["S1-2023", "median"] == pytest.approx(one.median(), rel=1e-5)
    assert letters.loc["S1-2023", "q0.015625"] == pytest.approx(one.quantile(1 / 64), rel=1e-5)


def test_kpis_and_versions(written, study, building) -> None:
    _, frames = study
    kpis = pd.read_csv(written.out_dir / "kpis.csv").set_index("run_id")
    ref = metrics.energy_kpis(frames["S0-2022"], building)
    assert kpis.loc["S0-2022", "total_cost_eur"] == pytest.approx(ref["total_cost_eur"], rel=1e-5)
    versions = pd.read_csv(written.out_dir / "versions.csv").set_index("run_id")
    assert versions.loc["S1-2023", "models"] == "residual:1 residual:2"
    assert versions.loc["S1-2023", "dataset"] == "synthetic-seed42"
    assert versions.loc["S1-2023", "eps_tilde_nonzero_share"] == pytest.approx(1.0)


def test_duplicate_scenario_year_is_refused(study, building, tmp_path: Path) -> None:
    runs, frames = study
    dup = pd.concat([runs, runs.iloc[[0]].assign(run_id="again")], ignore_index=True)
    with pytest.raises(InvalidInput, match="more than one run"):
        report.write_study_report(dup, {**frames, "again": frames["S0-2022"]}, tmp_path, building)


def test_missing_frame_is_refused(study, building, tmp_path: Path) -> None:
    runs, _ = study
    with pytest.raises(InvalidInput, match="no step frame"):
        report.write_study_report(runs, {}, tmp_path, building)


def test_letter_values_of_a_known_sample() -> None:
    v = np.arange(1, 129, dtype=float)  # 1..128
    lv = report.letter_values(v, depth=3)
    assert lv["median"] == pytest.approx(64.5)
    assert lv["q0.25"] == pytest.approx(np.quantile(v, 0.25))
    assert lv["q0.875"] == pytest.approx(np.quantile(v, 0.875))
    assert lv["n"] == 128


def test_a_report_without_degraded_steps_says_so(written: report.StudyReport) -> None:
    text = written.report_md.read_text()
    assert "## Degraded steps\n\nNo degraded steps" in text
    listed = pd.read_csv(written.out_dir / "degraded_steps.csv")
    assert list(listed.columns) == list(report.DEGRADED_COLUMNS) and listed.empty


def test_every_degraded_step_is_listed(study, building, tmp_path: Path) -> None:
    """Steps flagged degraded — one in the warm-up, two with two flags — are each listed with
    their run, step and flags, in the table and in report.md."""
    runs, frames = study
    frames = dict(frames)
    frame = frames["S1-2023"].copy()
    flags: list[list[str]] = [[] for _ in range(len(frame))]
    flags[3] = ["estimator_unavailable: unavailable: gone; ε̃ = 0"]            # warm-up
    flags[900] = ["estimator_unavailable: unavailable: gone; ε̃ = 0",
                  "solver_failed: time_limit; applied the rule-based fallback"]
    flags[901] = ["e_bat_clipped: measured 1e3 kWh outside the limits"]
    frame["degraded"] = flags
    frames["S1-2023"] = frame
    out = report.write_study_report(runs, frames, tmp_path, building)
    listed = pd.read_csv(tmp_path / "degraded_steps.csv")
    assert listed[["run_id", "step", "warmup"]].values.tolist() == [
        ["S1-2023", 3, True], ["S1-2023", 900, False], ["S1-2023", 901, False]]
    assert listed["reason"].tolist() == [";".join(f) for f in (flags[3], flags[900], flags[901])]
    text = out.report_md.read_text()
    assert "3 degraded steps in 1 run(s)" in text and "No degraded steps" not in text
    assert "| S1-2023 | 901 | False | e_bat_clipped: measured 1e3 kWh outside the limits |" in text
