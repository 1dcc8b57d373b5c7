"""The study with an identified model (issue 17 item 3): the S0i/S1i scenarios, the run list,
the fit's periods, the run config, and the report's 'Identified model' section."""

from __future__ import annotations

import re
from datetime import datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import pandas as pd
import pytest
from orchestrator_synthetic import make_run_frame

from services.orchestrator.run.identified import _matches, fit_plan, identified_path
from services.orchestrator.run.runner import MODEL_SOURCE_KEY, RunDriver, RunOptions
from services.orchestrator.run.scenarios import (
    IDENTIFIED_SCENARIOS,
    RunSpec,
    quick_period,
    retrain_due,
    scenario,
    study_runs,
    training_selections,
)
from services.orchestrator.study import report
from shared.building import Building
from shared.schemas.controller import MODEL_BUILDING_KEY


def test_s0i_and_s1i_train_like_s0_and_s1_and_need_the_s0_run_of_the_year_before(
        building: Building) -> None:
    period = quick_period(2023, building)
    for mine, like in (("S0i", "S0"), ("S1i", "S1")):
        due = [k for k in range(period.n_steps) if retrain_due(scenario(mine), period, k)]
        assert due == [k for k in range(period.n_steps)
                       if retrain_due(scenario(like), period, k)]
        assert scenario(mine).model_offset == -1 and scenario(mine).prior_offset is None
    t = datetime(2023, 2, 1, tzinfo=ZoneInfo("UTC"))
    sels = training_selections(scenario("S1i"), run_id="r", as_of_utc=t, prior_run_id=None)
    assert [(s.run_id, s.end_utc) for s in sels] == [("r", t)]   # own data only, as S1


def test_the_study_adds_them_on_request_only(building: Building) -> None:
    plain = study_runs(building)
    assert len(plain) == 13 and not {r.scenario for r in plain} & set(IDENTIFIED_SCENARIOS)
    runs = study_runs(building, identified=True)
    added = [r for r in runs if r.scenario in IDENTIFIED_SCENARIOS]
    assert sorted(r.key for r in added) == [("S0i", 2022), ("S0i", 2023), ("S1i", 2022),
                                            ("S1i", 2023)]
    assert {r.key: r.needs for r in added}[("S1i", 2023)] == (("S0", 2022),)
    assert [r.key for r in runs if r.scenario not in IDENTIFIED_SCENARIOS] == [
        r.key for r in plain]
    with pytest.raises(ValueError, match="lacks"):
        study_runs(building, s0_years=(2023,), eval_years=(2023,), scenarios=(),
                   identified=True)


def test_the_fit_trains_on_75_percent_and_keeps_the_horizon_where_it_can(
        building: Building) -> None:
    tz = ZoneInfo(building.site.timezone)
    start = datetime(2022, 1, 22, tzinfo=tz)
    quick = fit_plan(start, start + timedelta(days=14), building)
    # 14 days = 672 steps: 504 train (10.5 days), 168 validate; 48 steps fit in both
    assert quick.train.start_utc == pd.Timestamp(start).tz_convert("UTC")
    assert quick.train.end_utc == pd.Timestamp(start + timedelta(days=10.5)).tz_convert("UTC")
    assert quick.validate.start_utc == quick.train.end_utc
    assert quick.validate.end_utc == pd.Timestamp(start + timedelta(days=14)).tz_convert("UTC")
    assert (quick.horizon, quick.stride) == (48, 8)
    year = fit_plan(datetime(2022, 1, 1, tzinfo=tz), datetime(2023, 1, 1, tzinfo=tz), building)
    n_train = round(0.75 * 365 * 48)
    assert year.horizon == 48 and year.stride == -(-(n_train - 48) // 600) == 22
    short = fit_plan(start, start + timedelta(days=2), building)   # 96 steps: 72 / 24
    assert short.horizon == 12
    with pytest.raises(Exception, match="too short"):
        fit_plan(start, start + timedelta(hours=1), building)


def test_a_stored_description_is_reused_only_when_its_provenance_matches(
        building: Building) -> None:
    tz = ZoneInfo(building.site.timezone)
    start = datetime(2022, 1, 22, tzinfo=tz)
    plan = fit_plan(start, start + timedelta(days=14), building)
    prov = {"source": {"run_id": "S0-2022"}, "data_sha256": "abc",
            "base_building": {"fingerprint": building.fingerprint()},
            "train": {**plan.train.as_json(), "window_stride_steps": plan.stride},
            "validate": plan.validate.as_json(), "horizon_steps": plan.horizon}
    assert _matches(prov, "S0-2022", "abc", building, plan)
    assert not _matches(prov, "S0-2022", "abd", building, plan)   # other data
    assert not _matches(prov, "S0-2021", "abc", building, plan)
    assert not _matches({**prov, "horizon_steps": 24}, "S0-2022", "abc", building, plan)
    assert not _matches(None, "S0-2022", "abc", building, plan)
    assert identified_path(Path("/d"), "S0-2022-quick-x") == Path(
        "/d/buildings/identified-S0-2022-quick-x.yaml")


def _identified(building: Building, *, one_nom: float, one_id: float,
                at_bound: int) -> Building:
    params = {f"p{i}": {"nominal": 1.0, "identified": 2.0, "ratio": 2.0,
                        "at_bound": i < at_bound} for i in range(36)}
    prov = {"source": {"kind": "run", "run_id": "S0-2022-x"}, "horizon_steps": 48,
            "train": {"start_utc": "2022-01-21T23:00:00+00:00",
                      "end_utc": "2022-02-01T11:00:00+00:00"},
            "validate": {"start_utc": "2022-02-01T11:00:00+00:00",
                         "end_utc": "2022-02-04T23:00:00+00:00"},
            "parameters": params,
            "validation_rmse_k": {"weighted": {
                "one_step_nominal_k": one_nom, "one_step_identified_k": one_id,
                "horizon_nominal_k": 4.0, "horizon_identified_k": 1.25}}}
    return building.model_copy(update={"version": building.version + "+id.abc",
                                       "provenance": prov})


def _study(building: Building, plan, model: Building | None):
    runs, frames = [], {}
    for i, sc in enumerate(plan):
        run_id = f"{sc}-2023"
        config = ({MODEL_BUILDING_KEY: model.model_dump(mode="json")}
                  if sc.endswith("i") and model is not None else {})
        runs.append({"run_id": run_id, "scenario": sc, "year": 2023,
                     "dataset": "synthetic-seed42", "code_version": "0.1.0",
                     "building_fingerprint": building.fingerprint(), "status": "finished",
                     "config": config})
        frames[run_id] = make_run_frame(building, start_local="2022-12-25 00:00",
                                        n_steps=800, seed=i, error_scale_k=0.05)
    return pd.DataFrame(runs), frames


def _headings(text: str) -> list[str]:
    return re.findall(r"^#{2,3} .*$", text, flags=re.M)


def test_the_report_is_unchanged_without_identified_runs(building, tmp_path) -> None:
    runs, frames = _study(building, ["S0", "S1"], None)
    written = report.write_study_report(runs, frames, tmp_path / "a", building)
    runs_nc, _ = _study(building, ["S0", "S1"], None)
    plain = report.write_study_report(runs_nc.drop(columns=["config"]), frames, tmp_path / "b",
                                      building)
    assert "identified_model.csv" not in written.files
    assert "Identified model" not in written.report_md.read_text()
    assert _headings(written.report_md.read_text()) == _headings(plain.report_md.read_text())
    for name in ("summary.csv", "versions.csv", "kpis.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()


def test_the_report_lists_identified_runs_and_their_validation(building, tmp_path) -> None:
    model = _identified(building, one_nom=0.329, one_id=0.1822, at_bound=23)
    runs, frames = _study(building, ["S0", "S1", "S0i", "S1i"], model)
    written = report.write_study_report(runs, frames, tmp_path, building)
    text = written.report_md.read_text()
    heads = _headings(text)
    assert heads.index("## Identified model") == heads.index("## Energy and cost") - 1
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert summary["scenario"].tolist() == ["S0", "S0i", "S1", "S1i"]   # ordinary rows
    table = pd.read_csv(tmp_path / "identified_model.csv")
    assert len(table) == 1   # one model for both runs of the year
    row = table.iloc[0]
    assert row["runs"] == "S0i S1i" and row["identified_from"] == "S0-2022-x"
    assert row["one_step_nominal_mk"] == pytest.approx(329.0)
    assert row["one_step_identified_mk"] == pytest.approx(182.2)
    assert row["horizon_identified_mk"] == pytest.approx(1250.0)
    assert (row["n_at_bound"], row["n_parameters"]) == (23, 36)
    assert "| 23 of 36 |" in text and "182.2" in text


def test_only_identified_runs_carry_a_model_description(building: Building) -> None:
    driver = RunDriver(None, building, Path("/nowhere"), options=RunOptions(tag="t"))  # type: ignore[arg-type]
    period = quick_period(2023, building)
    plain = driver._run_create(RunSpec("S0", 2023, period), "S0-2023", "v").config
    assert MODEL_BUILDING_KEY not in plain and MODEL_SOURCE_KEY not in plain
    model = building.model_copy(update={"provenance": {"source": {"run_id": "S0-2022-t"}}})
    cfg = driver._run_create(RunSpec("S0i", 2023, period), "S0i-2023", "v", model).config
    assert cfg[MODEL_SOURCE_KEY] == "S0-2022-t"
    assert Building.model_validate(cfg[MODEL_BUILDING_KEY]).fingerprint() == model.fingerprint()
    assert {k: v for k, v in cfg.items() if k not in (MODEL_BUILDING_KEY, MODEL_SOURCE_KEY,
                                                      "scenario")} == {
        k: v for k, v in plain.items() if k != "scenario"}
