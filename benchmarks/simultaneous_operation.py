"""How often the controller heats and cools a zone in the same step, and whose heat it is (issue 17).

Reads the evaluated (non-warm-up) steps of runs from a study's SQLite store (read-only, so it
may run while the study goes on) and prints JSON per run: the share of steps in which a
heated zone gets more than 1 kW of heat while more than 1 kW is cooled away from it, the heat
cancelled that way (min(heat, cooling), mean over all steps of the period), per zone and for
winter (Dec–Feb), summer (Jun–Aug) and the year; and, in the steps where it happens, whether
the boiler was off (all heat is the CHP's, Q_rad < 1 kW) and whether the CHP ran at its limit.

    python benchmarks/simultaneous_operation.py --db var/resems.db S0-2023-full-synthetic-seed42
"""

from __future__ import annotations

import argparse
import json
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from shared.building import Building, load_building
from shared.plant import boiler_heat_kw

THRESHOLD_KW = 1.0
SEASONS = {"winter (Dec-Feb)": (12, 1, 2), "summer (Jun-Aug)": (6, 7, 8),
           "year": tuple(range(1, 13))}


def _run(con: sqlite3.Connection, building: Building, run_id: str) -> dict[str, Any]:
    rows = con.execute(
        "SELECT time_utc_us, q_heat_kw, q_cool_kw, p_chp_kw FROM steps "
        "WHERE run_id = ? AND NOT warmup ORDER BY step", (run_id,)).fetchall()
    if not rows:
        raise SystemExit(f"no evaluated steps of run {run_id!r}")
    q_heat = np.array([np.frombuffer(r[1], "<f8") for r in rows])   # the heated zones
    q_cool = np.array([np.frombuffer(r[2], "<f8") for r in rows])   # every zone, ≤ 0
    p_chp = np.array([r[3] for r in rows])
    month = pd.to_datetime(np.array([r[0] for r in rows]), unit="us", utc=True).tz_convert(
        building.site.timezone).month.to_numpy()
    heated = [i for i in range(building.n_zones) if i not in building.server_idx]
    names = [building.zones[i].name for i in heated]
    both = (q_heat > THRESHOLD_KW) & (q_cool[:, heated] < -THRESHOLD_KW)
    cancelled = np.where(both, np.minimum(q_heat, -q_cool[:, heated]), 0.0)
    out: dict[str, Any] = {"steps": len(rows), "chp_mean_kw_el": round(float(p_chp.mean()), 1)}
    for season, months in SEASONS.items():
        sel = np.isin(month, months)
        out[season] = {
            "chp_mean_kw_el": round(float(p_chp[sel].mean()), 1),
            "zones": {n: {"steps_pct": round(float(both[sel, j].mean() * 100), 1),
                          "cancelled_kw": round(float(cancelled[sel, j].mean()), 2)}
                      for j, n in enumerate(names)},
        }
    any_zone = both.any(axis=1)
    q_rad = boiler_heat_kw(building.plant, q_heat.sum(axis=1), p_chp)
    out["steps_with_any_zone_pct"] = round(float(any_zone.mean() * 100), 1)
    out["of_those_boiler_off_pct"] = round(float((q_rad[any_zone] < THRESHOLD_KW).mean() * 100), 1)
    out["other_steps_boiler_off_pct"] = round(float((q_rad[~any_zone] < THRESHOLD_KW).mean() * 100), 1)
    out["of_those_chp_at_limit_pct"] = round(float(
        (p_chp[any_zone] > building.plant.p_chp_max_kw - THRESHOLD_KW).mean() * 100), 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", type=Path, required=True, help="the study's SQLite store (resems.db)")
    ap.add_argument("runs", nargs="+", help="run ids")
    args = ap.parse_args()
    building = load_building()
    con = sqlite3.connect(f"file:{args.db}?mode=ro", uri=True)
    try:
        print(json.dumps({r: _run(con, building, r) for r in args.runs}, indent=1))
    finally:
        con.close()


if __name__ == "__main__":
    main()
