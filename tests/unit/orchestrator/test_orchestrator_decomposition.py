"""Where the tracking error comes from (issue 17 item 4): the SO/SOc scenarios, the
decomposition's arithmetic on a hand-made frame, and the report with and without them."""

from __future__ import annotations

import re

import pandas as pd
import pytest
from orchestrator_synthetic import make_run_frame

from services.orchestrator.run.scenarios import ORACLE_SCENARIOS, scenario, study_runs
from services.orchestrator.study import metrics, report
from shared.building import Building


def test_the_oracle_scenarios_need_no_prior_run_and_are_not_in_the_default_study(
        building: Building) -> None:
    so, soc = scenario("SO"), scenario("SOc")
    assert (so.eps_source, so.weight_monetary, so.prior_offset) == ("oracle", None, None)
    assert (soc.eps_source, soc.weight_monetary, soc.prior_offset) == ("oracle", 0.0, None)
    default = study_runs(building, quick=True)
    assert not {r.scenario for r in default} & set(ORACLE_SCENARIOS)
    with_oracle = study_runs(building, quick=True, oracle=True)
    added = [r for r in with_oracle if r not in default]
    assert sorted(r.key for r in added) == [("SO", 2022), ("SO", 2023), ("SOc", 2022),
                                            ("SOc", 2023)]
    assert all(r.needs == () for r in added)
    assert [r for r in with_oracle if r in default] == default


def test_decomposition_arithmetic_on_a_hand_made_frame() -> None:
    rows = [  # (scenario, year, period, RMSE [mK])
        ("S0", 2022, "full", 1200.0), ("S5", 2022, "full", 590.0),
        ("SO", 2022, "full", 400.0), ("SOc", 2022, "full", 250.0),
        ("S0", 2022, "2022-01", 1500.0), ("SO", 2022, "2022-01", 300.0),
        ("SOc", 2022, "2022-01", 280.0), ("S5", 2022, "2022-01", 700.0),
        # 2023 has no SOc: no decomposition for it
        ("S0", 2023, "full", 1180.0), ("SO", 2023, "full", 410.0),
    ]
    frame = pd.DataFrame(rows, columns=["scenario", "year", "period", "rmse_mk"])
    out = metrics.tracking_decomposition(frame.sample(frac=1.0, random_state=3))
    assert list(out.columns) == ["year", "period", "plant_limits_mk", "cost_tradeoff_mk",
                                 "estimation_S0_mk", "estimation_S5_mk"]
    assert out[["year", "period"]].values.tolist() == [[2022, "full"], [2022, "2022-01"]]
    full, jan = out.iloc[0], out.iloc[1]
    assert (full.plant_limits_mk, full.cost_tradeoff_mk) == (250.0, 150.0)
    assert (full.estimation_S0_mk, full.estimation_S5_mk) == (800.0, 190.0)
    assert (jan.plant_limits_mk, jan.cost_tradeoff_mk) == (280.0, 20.0)
    assert (jan.estimation_S0_mk, jan.estimation_S5_mk) == (1200.0, 400.0)
    # the parts add up to each scenario's RMSE
    assert full.plant_limits_mk + full.cost_tradeoff_mk + full.estimation_S0_mk == 1200.0


def test_decomposition_is_empty_without_both_oracle_scenarios() -> None:
    frame = pd.DataFrame([("S0", 2022, "full", 1.0), ("SO", 2022, "full", 0.5)],
                         columns=["scenario", "year", "period", "rmse_mk"])
    assert metrics.tracking_decomposition(frame).empty
    assert metrics.tracking_decomposition(frame.iloc[:0]).empty


def _study(building: Building, plan) -> tuple[pd.DataFrame, dict[str, pd.DataFrame]]:
    runs, frames = [], {}
    for i, (sc, scale) in enumerate(plan):
        run_id = f"{sc}-2023"
        runs.append({"run_id": run_id, "scenario": sc, "year": 2023,
                     "dataset": "synthetic-seed42", "code_version": "0.1.0",
                     "building_fingerprint": building.fingerprint(), "status": "finished"})
        frames[run_id] = make_run_frame(building, start_local="2022-12-25 00:00",
                                        n_steps=1_000, seed=i, error_scale_k=scale)
    return pd.DataFrame(runs), frames


EXPECTED_HEADINGS = ["## Prediction error and tracking", "### Full period", "### Monthly",
                     "### WARE distribution", "## Energy and cost", "## Versions",
                     "## Degraded steps"]   # issue 26: every report lists its degraded steps


def _headings(text: str) -> list[str]:
    return re.findall(r"^#{2,3} .*$", text, flags=re.M)


def test_the_report_is_unchanged_without_the_oracle_scenarios(building, tmp_path) -> None:
    runs, frames = _study(building, [("S0", 0.08), ("S5", 0.03)])
    written = report.write_study_report(runs, frames, tmp_path, building)
    assert "decomposition.csv" not in written.files
    assert not (tmp_path / "decomposition.csv").exists()
    text = written.report_md.read_text()
    assert _headings(text) == EXPECTED_HEADINGS
    assert "tracking error comes from" not in text
    assert written.tables is not None and written.tables.decomposition.empty


def test_the_report_splits_the_tracking_error_with_so_and_soc(building, tmp_path) -> None:
    runs, frames = _study(building, [("S0", 0.08), ("S5", 0.03), ("SO", 0.001),
                                     ("SOc", 0.001)])
    written = report.write_study_report(runs, frames, tmp_path, building)
    text = written.report_md.read_text()
    assert _headings(text) == [*EXPECTED_HEADINGS[:4], "## Where the tracking error comes from",
                               *EXPECTED_HEADINGS[4:]]
    dec = pd.read_csv(tmp_path / "decomposition.csv")
    summary = pd.read_csv(tmp_path / "summary.csv").set_index("scenario")
    full = dec.loc[dec["period"] == "full"].iloc[0]
    rmse = summary["rmse_mk"]
    assert full["plant_limits_mk"] == pytest.approx(rmse["SOc"], rel=1e-5)
    assert full["cost_tradeoff_mk"] == pytest.approx(rmse["SO"] - rmse["SOc"], rel=1e-5,
                                                     abs=1e-6)
    assert full["estimation_S0_mk"] == pytest.approx(rmse["S0"] - rmse["SO"], rel=1e-5)
    monthly = pd.read_csv(tmp_path / "monthly_metrics.csv")
    months = sorted(monthly["month"].unique())
    assert dec["period"].tolist() == ["full", *months]
    assert "plant limits (SOc)" in text and "estimation S5 (X − SO)" in text
