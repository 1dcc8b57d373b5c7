"""Twin benchmark (issue 3): FMU doStep time, advance latency over HTTP on loopback, and a
week of fixed-input simulation plotted to ``benchmarks/out/twin_week.png``.

    python benchmarks/bench_twin.py [--steps 336] [--http-steps 200] [--dataset synthetic-seed7]

Prints JSON. Uses the data-set store (``shared.boundary.store``) under a temporary data dir
unless ``--data-dir`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

OUT_DIR = Path(__file__).resolve().parent / "out"
HEAT_SHARE = 0.2  # fixed heating of the week plot, share of each zone's maximum


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def bench_dostep(building, fmu, frame, n: int) -> dict:
    from services.twin.boundary import boundary_row
    from services.twin.engine import Command, EngineOptions
    from services.twin.fmu_model import FmuTwinEngine

    nb = len(building.building_idx)
    cmd = Command(np.full(nb, 40.0), np.zeros(building.n_zones), 0.0, 100.0)
    eng = FmuTwinEngine(fmu, building, EngineOptions())
    rows = [boundary_row(frame, k % len(frame), building) for k in range(min(n, len(frame)))]
    raw, full = [], []
    try:
        for k in range(n):
            row = rows[k % len(rows)]
            t0 = time.perf_counter()
            eng.step(row, cmd, 1800.0)
            t1 = time.perf_counter()
            eng.outputs()
            t2 = time.perf_counter()
            raw.append((t1 - t0) * 1e6)
            full.append((t2 - t0) * 1e6)
        t0 = time.perf_counter()
        blob = eng.get_state()
        eng.set_state(blob)
        snap_us = (time.perf_counter() - t0) * 1e6
    finally:
        eng.close()
    return {"n": n, "set_inputs_and_dostep_median_us": statistics.median(raw),
            "set_inputs_and_dostep_p95_us": _pct(raw, 95),
            "dostep_plus_outputs_median_us": statistics.median(full),
            "state_bytes": len(blob), "get_and_set_state_us": snap_us}


def bench_http(building, data_dir: Path, dataset: str, start: pd.Timestamp, n: int) -> dict:
    """Advance latency against ``ems serve twin``-style uvicorn in a separate process."""
    from shared.clients.twin import TwinClient
    from shared.schemas.gateway import Inputs, SimulationCreate

    port = _free_port()
    env = {**os.environ, "EMS_DATA_DIR": str(data_dir)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "services.twin.app:create_app",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
        env=env, cwd=Path(__file__).resolve().parent.parent)
    client = TwinClient(f"http://127.0.0.1:{port}")
    nb = len(building.building_idx)
    adv, cycle = [], []
    try:
        for _ in range(300):
            if client.is_ready():
                break
            time.sleep(0.05)
        sim = client.create_simulation(SimulationCreate(dataset=dataset, year=start.year,
                                                        start_utc=start.to_pydatetime()))
        for k in range(n):
            t0 = time.perf_counter()
            client.measurements(sim.id)
            client.put_inputs(sim.id, Inputs(step=k, q_heat_kw=[40.0] * nb,
                                             q_cool_kw=[0.0] * building.n_zones, p_bat_kw=0.0,
                                             p_chp_kw=100.0))
            t1 = time.perf_counter()
            client.advance(sim.id, k)
            t2 = time.perf_counter()
            client.forecast(sim.id, 48)
            t3 = time.perf_counter()
            adv.append((t2 - t1) * 1e3)
            cycle.append((t3 - t0) * 1e3)
        client.delete_simulation(sim.id)
    finally:
        client.close()
        proc.terminate()
        proc.wait(timeout=10)
    return {"n": n, "advance_median_ms": statistics.median(adv), "advance_p95_ms": _pct(adv, 95),
            "measure_inputs_advance_forecast48_median_ms": statistics.median(cycle),
            "measure_inputs_advance_forecast48_p95_ms": _pct(cycle, 95),
            "server": "uvicorn --factory services.twin.app:create_app in a subprocess, loopback"}


def week_plot(building, fmu, frame: pd.DataFrame, path: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from services.twin.boundary import boundary_row
    from services.twin.engine import Command, EngineOptions
    from services.twin.fmu_model import FmuTwinEngine

    nb = len(building.building_idx)
    heat = HEAT_SHARE * building.vector("q_heat_max_kw")[building.building_idx]  # fixed inputs
    cool = np.zeros(building.n_zones)
    # server rooms: cooling equal to the mean server heat
    cool[building.server_idx] = -building.vector("server_mean_kw")[building.server_idx]
    cmd = Command(heat, cool, 0.0, 100.0)
    eng = FmuTwinEngine(fmu, building, EngineOptions(sensor_noise_sigma_k=building.twin.sensor_noise_sigma_k))
    rec: dict[str, list] = {"air": [], "mass": [], "meas": [], "gains": []}
    try:
        for k in range(len(frame)):
            eng.step(boundary_row(frame, k, building), cmd, 1800.0)
            o = eng.outputs()
            rec["air"].append(o.theta_air_node_degc)
            rec["mass"].append(o.theta_mass_degc)
            rec["meas"].append(o.theta_degc)
            rec["gains"].append(o.gains_kw)
    finally:
        eng.close()
    t = frame.index[1:].append(frame.index[-1:] + pd.Timedelta(minutes=30))
    air, mass = np.array(rec["air"]), np.array(rec["mass"])
    gains = pd.DataFrame(rec["gains"], index=t)
    fig, ax = plt.subplots(4, 1, figsize=(12, 13), sharex=True)
    colors = plt.cm.tab10(np.arange(building.n_zones) % 10)
    for i in building.building_idx:
        ax[0].plot(t, air[:, i], color=colors[i], lw=1, label=building.zone_names[i])
        ax[0].plot(t, mass[:, i], color=colors[i], lw=1, ls="--")
    ax[0].set_ylabel("°C")
    ax[0].set_title(f"building zones: air node (solid), mass node (dashed); heating fixed at "
                    f"{HEAT_SHARE:.0%} of max, P_chp = 100 kW ({nb} zones)")
    ax[0].legend(ncol=4, fontsize=8)
    for i in building.server_idx:
        ax[1].plot(t, air[:, i], color=colors[i], lw=1, label=f"{building.zone_names[i]} air")
        ax[1].plot(t, mass[:, i], color=colors[i], lw=1, ls="--")
    ax[1].set_ylabel("°C")
    ax[1].set_title("server rooms (cooling fixed at the mean server heat)")
    ax[1].legend(fontsize=8)
    ax[2].plot(frame.index, frame["theta_air_degc"], label="ambient air")
    ax[2].plot(frame.index, frame["theta_ground_degc"], label="ground (Kusuda–Achenbach)")
    ax[2].set_ylabel("°C")
    ax[2].legend(fontsize=8)
    for col, label in [("q_plug_total_kw", "plug/process"), ("q_occupants_total_kw", "occupants"),
                       ("q_sun_total_kw", "sun"), ("q_server_total_kw", "servers"),
                       ("q_ground_total_kw", "ground (into zones)")]:
        ax[3].plot(gains.index, gains[col], lw=1, label=label)
    ax[3].set_ylabel("kW")
    ax[3].set_title("heat gains (all zones)")
    ax[3].legend(ncol=5, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return {"png": str(path), "steps": len(frame),
            "theta_air_range_degc": [float(air[:, building.building_idx].min()),
                                     float(air[:, building.building_idx].max())]}


def main(argv: list[str] | None = None) -> int:
    from services.twin.fmu_model import assemble_fmu
    from shared.boundary.store import load_span
    from shared.building import load_building

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=336)
    ap.add_argument("--dostep-samples", type=int, default=2000)
    ap.add_argument("--http-steps", type=int, default=200)
    ap.add_argument("--dataset", default="synthetic-seed7")
    ap.add_argument("--start", default="2023-01-09T00:00:00Z")
    ap.add_argument("--data-dir", type=Path, default=None)
    args = ap.parse_args(argv)
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="bench-twin-"))
    building = load_building()
    start = pd.Timestamp(args.start)
    frame = load_span(args.dataset, start, start + pd.Timedelta(minutes=30) * args.steps,
                      data_dir, building=building)
    fmu = assemble_fmu(building, data_dir / "twin" / "fmu")
    result = {
        "dostep": bench_dostep(building, fmu, frame, args.dostep_samples),
        "http": bench_http(building, data_dir, args.dataset, start, args.http_steps),
        "week": week_plot(building, fmu, frame, OUT_DIR / "twin_week.png"),
    }
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
