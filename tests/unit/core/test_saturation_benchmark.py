"""benchmarks/saturation.py on synthetic step records in a datastore schema (SQLite)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from services.datastore.tables import metadata, runs, steps
from shared.building import Building, load_building

RUN = "S0-2023-test"
BLOCKS = {"DJF": "2023-01-10", "MAM": "2023-04-10", "JJA": "2023-07-10", "SON": "2023-10-10"}
PER_BLOCK = 10
WARMUP = 2


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    path = Path(__file__).parents[3] / "benchmarks" / "saturation.py"
    spec = importlib.util.spec_from_file_location("saturation_bench", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def delivered_over(b: Building, s: int) -> dict:
    """What was delivered over step s (the record of step s + 1 carries it)."""
    heat = np.zeros(len(b.building_idx))
    cool = np.full(b.n_zones, -5.0)
    i_on, i_ha, i_s1 = (b.zone_names.index(n) for n in ("office_north", "hall_a", "server_1"))
    h_on = b.zones[i_on].q_heat_max_kw
    c_ha, c_s1 = b.zones[i_ha].q_cool_max_kw, b.zones[i_s1].q_cool_max_kw
    # DJF holds steps 0..9 (0, 1 warm-up): office_north at its heating limit in 2..5, within
    # 0.5 kW at 6, not at 7, off at 8, 9 → 5 of 8 evaluated steps; the warm-up steps at the
    # limit too, which must not count
    heat[i_on] = {0: h_on, 1: h_on, 2: h_on, 3: h_on, 4: h_on, 5: h_on, 6: h_on - 0.4,
                  7: h_on - 0.6}.get(s, 0.0)
    # JJA holds steps 20..29: hall_a at its cooling limit in 20..22 and within 0.5 kW at 23
    # → 4 of 10; step 19 (MAM, delivered in the first JJA record) at the limit → MAM 1 of 10
    cool[i_ha] = {19: -c_ha, 20: -c_ha, 21: -c_ha, 22: -c_ha, 23: -c_ha + 0.4}.get(s, -c_ha / 2)
    if s >= 30:          # SON: server_1 at its cooling limit throughout
        cool[i_s1] = -c_s1
    return {"q_heat_kw": heat.tolist(), "q_cool_kw": cool.tolist(), "p_bat_kw": 0.0,
            "p_chp_kw": 0.0, "q_rad_kw": 0.0, "p_grid_kw": 0.0}


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    b = load_building()
    path = tmp_path_factory.mktemp("db") / "resems.db"
    engine = sa.create_engine(f"sqlite:///{path}")
    metadata.create_all(engine)
    blob = np.zeros(b.n_zones).astype("<f8").tobytes()
    rows = []
    step = 0
    for start in BLOCKS.values():
        for t in pd.date_range(start, periods=PER_BLOCK, freq="30min", tz="UTC"):
            rows.append({"run_id": RUN, "step": step, "time_utc_us": int(t.value // 1000),
                         "warmup": step < WARMUP, "content_hash": "x", "theta_degc": blob,
                         "e_bat_kwh": 49.0, "theta_air_degc": 0.0, "p_dem_kw": -250.0,
                         "p_server_kw": blob[:16], "p_pv_kw": 0.0, "tod_h": 0.0, "dow": 0,
                         "q_heat_kw": blob, "q_cool_kw": blob, "p_bat_kw": 0.0, "p_chp_kw": 0.0,
                         "p_grid_kw": 0.0, "x_hat_next_degc": blob, "eps_tilde_0": blob,
                         "cost_terms": {}, "degraded": [],
                         "delivered": None if step == 0 else delivered_over(b, step - 1)})
            step += 1
    with engine.begin() as con:
        con.execute(runs.insert(), [{"run_id": RUN, "scenario": "S0", "year": 2023,
                                     "dataset": "synthetic-seed42",
                                     "building_fingerprint": b.fingerprint(), "code_version": "t",
                                     "config": {}, "status": "done", "last_step": step - 1,
                                     "create_hash": "h", "created_utc_us": 0,
                                     "updated_utc_us": 0}])
        con.execute(steps.insert(), rows)
    engine.dispose()
    return path


def _run(bench: ModuleType, db: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> dict:
    bench.main(["--db", str(db), *extra, RUN])
    return json.loads(capsys.readouterr().out)[RUN]


def test_shares_per_zone_and_season(bench: ModuleType, db: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = _run(bench, db, capsys)
    b = load_building()
    assert out["run_building_fingerprint"] == b.fingerprint() == out["limits_from"]["fingerprint"]
    assert out["steps"] == {"DJF": 8, "MAM": 10, "JJA": 10, "SON": 9}
    z = out["zones"]
    assert z["office_north"]["DJF"]["heat_at_limit_pct"] == 62.5      # 5 of 8
    assert z["office_north"]["JJA"]["heat_at_limit_pct"] == 0.0
    assert z["hall_a"]["JJA"]["cool_at_limit_pct"] == 40.0            # 4 of 10
    assert z["hall_a"]["MAM"]["cool_at_limit_pct"] == 10.0            # step 19
    assert z["server_1"]["SON"]["cool_at_limit_pct"] == 100.0
    assert z["server_1"]["DJF"]["cool_at_limit_pct"] == 0.0
    assert z["server_1"]["SON"]["heat_at_limit_pct"] is None          # no heating
    assert set(z) == set(b.zone_names) and set(z["canteen"]) == {"DJF", "MAM", "JJA", "SON"}


def test_limits_come_from_the_given_description(bench: ModuleType, db: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    b = load_building()
    data = b.model_dump(mode="json")
    for zone in data["zones"]:
        if zone["name"] == "hall_a":
            zone["q_cool_max_kw"] += 50.0
        if zone["name"] == "office_north":
            zone["q_heat_max_kw"] -= 0.5         # step 7's limit − 0.6 kW is now within 0.5 kW
    path = tmp_path / "b.yaml"
    path.write_text(yaml.safe_dump(data))
    out = _run(bench, db, capsys, "--building", str(path))
    assert out["zones"]["hall_a"]["JJA"]["cool_at_limit_pct"] == 0.0
    assert out["zones"]["office_north"]["DJF"]["heat_at_limit_pct"] == 75.0   # 6 of 8
    assert out["limits_from"]["fingerprint"] != out["run_building_fingerprint"]


def test_unknown_run_is_an_error(bench: ModuleType, db: Path) -> None:
    with pytest.raises(SystemExit, match="no steps"):
        bench.main(["--db", str(db), "nope"])
