"""How often each zone's heating and cooling run at their limit, per season (issue 17, item 2).

Reads the step records of runs from a study's SQLite store (read-only, so it may run while the
study goes on) and prints JSON per run, per zone and per season (DJF, MAM, JJA, SON in the
building's local time; warm-up steps excluded): the share of steps in which the *delivered*
heating is at its limit (≥ limit − 0.5 kW) and the delivered cooling at its limit
(≤ −limit + 0.5 kW). The limits are the capacities of ``--building`` (default the shipped
description) — pass the description a run was made with, or one proposed by
``ems building design-loads --write`` to see which limits the run's demand would have hit.

A record at step k holds what was delivered over k−1 → k, so that value is counted for step
k−1: its time and its warm-up flag.

    python benchmarks/saturation.py --db var/resems.db S0-2023-full-synthetic-seed42
"""

from __future__ import annotations

import argparse
import json
import sqlite3
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from shared.building import Building, load_building

TOLERANCE_KW = 0.5
"""Delivered within this of the limit counts as at the limit [kW]."""
SEASONS = {"DJF": (12, 1, 2), "MAM": (3, 4, 5), "JJA": (6, 7, 8), "SON": (9, 10, 11)}


def delivered_steps(rows: Sequence[tuple[int, int, bool | int, str | None]],
                    building: Building) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From records (step, time_utc_us, warmup, delivered JSON) ordered by step: the delivered
    heating (T, building zones) and cooling (T, zones) [kW] and the local month of the step
    each was delivered over, warm-up steps left out."""
    by_step = {int(r[0]): (int(r[1]), bool(r[2])) for r in rows}
    heat, cool, times = [], [], []
    for step, _, _, blob in rows:
        if blob is None:
            continue
        prev = by_step.get(int(step) - 1)
        if prev is None or prev[1]:          # no record of the step it belongs to, or warm-up
            continue
        d = json.loads(blob) if isinstance(blob, str | bytes) else blob
        heat.append(np.asarray(d["q_heat_kw"], float))
        cool.append(np.asarray(d["q_cool_kw"], float))
        times.append(prev[0])
    n_b = len(building.building_idx)
    if not times:
        return np.zeros((0, n_b)), np.zeros((0, building.n_zones)), np.zeros(0, int)
    month = pd.to_datetime(np.array(times), unit="us", utc=True).tz_convert(
        building.site.timezone).month.to_numpy()
    q_heat, q_cool = np.vstack(heat), np.vstack(cool)
    if q_heat.shape[1] != n_b or q_cool.shape[1] != building.n_zones:
        raise SystemExit(f"the records deliver {q_heat.shape[1]} heated and {q_cool.shape[1]} "
                         f"cooled zones; the building description has {n_b} and "
                         f"{building.n_zones}: pass the one the run was made with (--building)")
    return q_heat, q_cool, month


def saturation(q_heat: np.ndarray, q_cool: np.ndarray, month: np.ndarray,
               building: Building) -> dict[str, Any]:
    """Per zone and season the share of steps [%] with heating and cooling at their limits;
    None where a zone has no such plant (limit 0) or a season has no step."""
    heat_max = building.vector("q_heat_max_kw")
    cool_max = building.vector("q_cool_max_kw")
    heat_at = np.zeros(q_cool.shape, bool)
    heat_at[:, building.building_idx] = q_heat >= heat_max[building.building_idx] - TOLERANCE_KW
    cool_at = q_cool <= -cool_max + TOLERANCE_KW
    zones: dict[str, Any] = {}
    for i, z in enumerate(building.zones):
        per: dict[str, Any] = {}
        for season, months in SEASONS.items():
            sel = np.isin(month, months)
            n = int(sel.sum())

            def pct(at: np.ndarray, limit: float, sel: np.ndarray = sel, n: int = n) -> float | None:
                return None if n == 0 or limit <= 0 else round(float(at[sel].mean() * 100), 1)

            per[season] = {"heat_at_limit_pct": pct(heat_at[:, i], heat_max[i]),
                           "cool_at_limit_pct": pct(cool_at[:, i], cool_max[i])}
        zones[z.name] = per
    return {"steps": {s: int(np.isin(month, m).sum()) for s, m in SEASONS.items()},
            "zones": zones}


def run_saturation(con: sqlite3.Connection, building: Building, run_id: str) -> dict[str, Any]:
    rows = con.execute("SELECT step, time_utc_us, warmup, delivered FROM steps "
                       "WHERE run_id = ? ORDER BY step", (run_id,)).fetchall()
    if not rows:
        raise SystemExit(f"no steps of run {run_id!r}")
    q_heat, q_cool, month = delivered_steps(rows, building)
    if len(month) == 0:
        raise SystemExit(f"run {run_id!r} has no evaluated step with delivered values")
    found = con.execute("SELECT building_fingerprint FROM runs WHERE run_id = ?",
                        (run_id,)).fetchone()
    return {"run_building_fingerprint": found[0] if found else None,
            "limits_from": {"name": building.name, "version": building.version,
                            "fingerprint": building.fingerprint()},
            **saturation(q_heat, q_cool, month, building)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--db", type=Path, required=True, help="the study's SQLite store (resems.db)")
    ap.add_argument("--building", type=Path, default=None,
                    help="building description whose capacities are the limits "
                         "(default: the shipped one)")
    ap.add_argument("runs", nargs="+", help="run ids")
    args = ap.parse_args(argv)
    if not args.db.exists():
        raise SystemExit(f"no database {args.db}")
    building = load_building(args.building)
    con = sqlite3.connect(f"file:{args.db}?mode=ro", uri=True)
    try:
        print(json.dumps({r: run_saturation(con, building, r) for r in args.runs}, indent=1))
    finally:
        con.close()


if __name__ == "__main__":
    main()
