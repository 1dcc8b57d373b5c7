"""Estimator benchmark (DESIGN §10: training ≤ 10 s for a year, prediction median ≤ 5 ms).

Prints JSON:

* ``training`` — one training request (the default: 20 % chronological hold-out, then a refit
  on all rows, i.e. two fits per regressor) on one and two years of half-hourly synthetic
  residuals, for each regressor kind used for both zone groups and for the default pair
  (XGBoost building zones, linear server zones); wall and CPU seconds and each group's fit time.
* ``predict_http`` — latency of one 48-step horizon through ``EstimatorClient.predict`` and
  through a raw ``httpx`` POST against the service run by uvicorn in its own process on
  loopback, by alias; the server-side time of the prediction (``Server-Timing`` header), and
  the ``GET /health`` round trip measured alongside as the HTTP floor of the machine at that
  moment; plus the in-process core latency for reference. ``machine.load_avg_1m`` says how
  busy the shared cores were.

XGBoost is limited to ``--nthread`` threads (default 1) and the MLP to one BLAS thread.

Usage: ``python benchmarks/bench_estimator.py [--years 1 2] [--requests 500] [--nthread 1]``
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np

from services.estimator.core import EstimatorService
from services.estimator.registry import ArtifactStore, Registry, make_engine
from services.estimator.settings import EstimatorSettings
from services.estimator.sources import InMemoryTrainingSource
from services.estimator.synthetic import STEPS_PER_DAY, synthetic_features, synthetic_run
from shared.building import load_building
from shared.clients.estimator import EstimatorClient
from shared.schemas.estimator import (
    FeatureFrame,
    LinearSpec,
    MlpSpec,
    PredictRequest,
    Selection,
    TrainRequest,
    XGBoostSpec,
)

HORIZON = 48
CONFIGS = {
    "default (xgboost + linear)": (XGBoostSpec(), LinearSpec()),
    "xgboost": (XGBoostSpec(), XGBoostSpec()),
    "mlp": (MlpSpec(), MlpSpec()),
    "linear": (LinearSpec(), LinearSpec()),
}


def _stats(samples_s: list[float]) -> dict:
    a = np.asarray(samples_s) * 1e3
    return {"n": int(a.size), "median_ms": round(float(np.median(a)), 3),
            "p95_ms": round(float(np.percentile(a, 95)), 3),
            "p99_ms": round(float(np.percentile(a, 99)), 3),
            "mean_ms": round(float(a.mean()), 3)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def bench_training(svc: EstimatorService, years: list[int]) -> list[dict]:
    out = []
    for n_years in years:
        run = f"synthetic-{n_years}y"
        for label, (bspec, sspec) in CONFIGS.items():
            req = TrainRequest(selections=[Selection(run_id=run)], building=bspec, server=sspec)
            t0, c0 = time.perf_counter(), time.process_time()
            mv = svc.train("bench-train", req)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            out.append({"years": n_years, "rows": mv.n_rows, "regressors": label,
                        "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
                        "fit_time_s": {g.group: round(g.fit_time_s, 3) for g in mv.groups},
                        "holdout_mae_mean_k": {g.group: round(float(np.mean(g.holdout_mae_k)), 5)
                                               for g in mv.groups if g.holdout_mae_k}})
            print(f"trained {label} on {n_years} y in {wall:.2f} s", file=sys.stderr)
    return out


def bench_predict(data_dir: Path, frame: FeatureFrame, n_requests: int, nthread: int) -> dict:
    port = _free_port()
    env = {**os.environ, "EMS_DATA_DIR": str(data_dir), "EMS_ESTIMATOR_NTHREAD": str(nthread),
           "OMP_NUM_THREADS": "1"}
    env.pop("EMS_API_TOKEN", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "services.estimator.app:create_app",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning", "--no-access-log"],
        env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError("the estimator did not start")
            time.sleep(0.2)
        req = PredictRequest(model="bench", alias="active", features=frame)
        client = EstimatorClient(base)
        raw = httpx.Client(base_url=base)
        body = req.model_dump_json()
        for _ in range(20):  # warm: model load and cache, connections
            client.predict(req)
            raw.post("/predict", content=body, headers={"Content-Type": "application/json"})
        typed, plain, server, floor = [], [], [], []
        for _ in range(n_requests):
            t0 = time.perf_counter()
            raw.get("/health")
            floor.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            p = client.predict(req)
            typed.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r = raw.post("/predict", content=body, headers={"Content-Type": "application/json"})
            plain.append(time.perf_counter() - t0)
            assert r.status_code == 200
            server.append(float(r.headers["server-timing"].split("dur=")[1]) / 1e3)
        assert len(p.eps_k) == HORIZON
        client.close()
        raw.close()
        return {"horizon": HORIZON, "typed_client": _stats(typed), "raw_httpx": _stats(plain),
                "server_side_predict": _stats(server), "health_round_trip": _stats(floor),
                "served_version": p.version}
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description="estimator training and prediction benchmark")
    p.add_argument("--years", type=int, nargs="+", default=[1, 2])
    p.add_argument("--requests", type=int, default=500)
    p.add_argument("--nthread", type=int, default=1, help="xgboost threads")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    b = load_building()
    start = datetime(2021, 1, 1, tzinfo=UTC)
    source = InMemoryTrainingSource({
        f"synthetic-{n}y": synthetic_run(b, start, n * 365 * STEPS_PER_DAY, seed=args.seed)
        for n in args.years})
    with tempfile.TemporaryDirectory(prefix="bench-estimator-") as tmp:
        data_dir = Path(tmp)
        settings = EstimatorSettings(data_dir=data_dir)
        engine = make_engine(settings.registry_url)
        svc = EstimatorService(registry=Registry(engine), artifacts=ArtifactStore(
            settings.artifact_dir), source=source, building=b, nthread=args.nthread)
        training = bench_training(svc, args.years)
        # the model served in the HTTP benchmark: the default pair on one year
        mv = svc.train("bench", TrainRequest(selections=[Selection(run_id=f"synthetic-{args.years[0]}y")]))
        svc.set_alias("bench", "active", mv.version)
        cols = synthetic_features(b, datetime(2022, 6, 1, tzinfo=UTC), HORIZON, args.seed + 1)[1]
        frame = FeatureFrame(columns={k: v.tolist() for k, v in cols.items()})
        req = PredictRequest(model="bench", alias="active", features=frame)
        core = []
        for _ in range(args.requests):
            t0 = time.perf_counter()
            svc.predict(req)
            core.append(time.perf_counter() - t0)
        engine.dispose()
        http = bench_predict(data_dir, frame, args.requests, args.nthread)
    result = {
        "machine": {"cpus": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2)},
        "xgboost_nthread": args.nthread, "mlp_blas_threads": 1,
        "training": training,
        "predict_in_process": _stats(core),
        "predict_http": http,
        "targets": {"training_one_year_s": 10.0, "predict_median_ms": 5.0},
    }
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
