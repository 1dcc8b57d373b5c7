"""Datastore benchmark (DESIGN §10): write throughput and read time for a year of one run.

Starts one uvicorn datastore process per engine (SQLite file, PostgreSQL in a throw-away
schema) and talks to it over loopback HTTP with the typed client. Prints JSON.

    python benchmarks/bench_datastore.py [--steps 17856] [--single 300] [--horizon 48]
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
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import psycopg

from services.datastore.synthetic import WARMUP_STEPS, synthetic_steps
from shared.clients.datastore import DatastoreClient
from shared.schemas.datastore import RunCreate, TrainingQuery
from shared.schemas.estimator import Selection

YEAR_STEPS = 17_520 + WARMUP_STEPS  # a year of half-hour steps plus the 7-day warm-up
PG_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
PG_DSN = "postgresql://postgres@127.0.0.1:5432/test"
COLUMN_FIELDS = ["time_utc", "theta_degc", "residual_prev", "x_hat_next_degc", "eps_tilde_0",
                 "p_dem_kw", "theta_air_degc", "p_grid_kw", "warmup"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def _service(env_extra: dict[str, str]) -> Iterator[str]:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("EMS_")} | env_extra
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "services.datastore.app:create_app",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"], env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(f"{url}/ready", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        proc.wait(20)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def bench_engine(url: str, steps: int, single: int, horizon: int) -> dict:
    recs = synthetic_steps(steps, seed=42, horizon=horizon or None)
    with DatastoreClient(url, timeout_s=600) as client:
        def new_run(tag: str) -> str:
            return client.create_run(RunCreate(
                run_id=f"bench-{tag}-{uuid.uuid4().hex[:6]}", scenario="S0", year=2023,
                dataset="synthetic", building_fingerprint="bench", code_version="bench")).run_id

        run = new_run("batched")
        warm = new_run("warm")  # first calls pay imports (pandas, pyarrow) on both sides
        client.write_steps(warm, recs[:10])
        client.read_columns_frame(warm, COLUMN_FIELDS)
        res, t_batch = _timed(lambda: client.write_steps(run, recs))
        assert res.written == steps
        _, t_again = _timed(lambda: client.write_steps(run, recs))
        one = new_run("single")

        def one_by_one() -> None:
            for rec in recs[:single]:
                client.write_steps(one, [rec])

        _, t_single = _timed(one_by_one)
        cols, t_cols = _timed(lambda: client.read_columns(run, COLUMN_FIELDS))
        assert len(cols["step"]) == steps
        frame, t_parquet = _timed(lambda: client.read_columns_frame(run, COLUMN_FIELDS))
        assert len(frame) == steps
        _, t_all_cols = _timed(lambda: client.read_columns_frame(run))
        full, t_records = _timed(lambda: client.read_steps(run))
        assert full[-1] == recs[-1]
        train, t_train = _timed(lambda: client.training_data(
            TrainingQuery(selections=[Selection(run_id=run)])))
    return {
        "steps": steps,
        "horizon_rows": horizon,
        "write_batched_steps_per_s": round(steps / t_batch, 1),
        "write_batched_s": round(t_batch, 3),
        "rewrite_unchanged_steps_per_s": round(steps / t_again, 1),
        "write_one_by_one_steps_per_s": round(single / t_single, 1),
        "write_one_by_one_n": single,
        "read_columns_json_s": round(t_cols, 3),
        "read_columns_parquet_s": round(t_parquet, 3),
        "read_all_columns_parquet_s": round(t_all_cols, 3),
        "read_step_records_s": round(t_records, 3),
        "training_data_s": round(t_train, 3),
        "training_rows": train.n_rows,
        "column_fields": COLUMN_FIELDS,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=YEAR_STEPS, help="steps of the year run")
    ap.add_argument("--single", type=int, default=300, help="steps written one per request")
    ap.add_argument("--horizon", type=int, default=48, help="ε̃ horizon rows per record (0: none)")
    ap.add_argument("--engines", default="sqlite,postgres")
    args = ap.parse_args()
    out: dict = {"benchmark": "datastore", "transport": "uvicorn on loopback, typed client",
                 "load_average_1min_before": round(os.getloadavg()[0], 2)}
    engines = args.engines.split(",")
    if "sqlite" in engines:
        with tempfile.TemporaryDirectory() as tmp, _service({"EMS_DATA_DIR": tmp}) as url:
            out["sqlite"] = bench_engine(url, args.steps, args.single, args.horizon)
            out["sqlite"]["db_file_mb"] = round(
                sum(p.stat().st_size for p in Path(tmp).glob("resems.db*")) / 2**20, 1)
    if "postgres" in engines:
        schema = f"ems_bench_{uuid.uuid4().hex[:10]}"
        try:
            with _service({"EMS_DATABASE_URL": PG_URL, "EMS_DB_SCHEMA": schema}) as url:
                out["postgres"] = bench_engine(url, args.steps, args.single, args.horizon)
        finally:
            with psycopg.connect(PG_DSN, autocommit=True) as conn:
                conn.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
    out["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    out["cpu_count"] = os.cpu_count()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
