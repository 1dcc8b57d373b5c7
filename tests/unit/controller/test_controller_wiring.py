"""The app's own wiring (real clients from URLs): nothing reachable → /solve still works,
/ready says what is missing, a cycle answers 503 problem details and changes nothing."""

from __future__ import annotations

from fastapi.testclient import TestClient

from services.controller.app import create_app
from services.controller.settings import ControllerSettings

DEAD = "http://127.0.0.1:9"   # discard port: nothing listens


def test_unreachable_dependencies() -> None:
    settings = ControllerSettings(twin_url=DEAD, estimator_url=DEAD, datastore_url=DEAD,
                                  horizon_steps=4, http_timeout_s=0.5)
    with TestClient(create_app(settings)) as tc:
        ready = tc.get("/ready")
        assert ready.status_code == 503
        checks = ready.json()["checks"]
        assert checks["default_solver"]
        assert checks["datastore"] is False and checks["twin"] is False
        solved = tc.post("/solve", json={"theta_degc": [21.0] * 9, "e_bat_kwh": 50.0,
                                         "theta_air_degc": [3.0] * 4, "p_dem_kw": [-250.0] * 4,
                                         "p_pv_kw": [0.0] * 4})
        assert solved.status_code == 200 and solved.json()["ok"]
        cyc = tc.post("/cycles", json={"run_id": "r1", "simulation_id": "s1", "step": 0})
        assert cyc.status_code == 503
        assert cyc.headers["content-type"].startswith("application/problem+json")
        assert cyc.json()["code"] == "unavailable"
