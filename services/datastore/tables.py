"""The datastore's tables (SQLAlchemy Core). Migrations in ``migrations/versions`` create them.

``steps`` holds one row per (run, step). Scalars are columns; per-zone lists are float64
little-endian blobs (``<f8``): a year of one run decodes with one ``numpy.frombuffer`` per
field, which is what makes columnar reads fast. ``eps_tilde_horizon`` is a (rows × zones)
blob with its row count beside it, in its own table ``step_horizons``; small structured fields (``delivered``, ``cost_terms``,
``degraded``) are JSON. ``content_hash`` is the sha256 of the record's canonical JSON, the
idempotence check of DESIGN §7.
"""

from __future__ import annotations

import sqlalchemy as sa

metadata = sa.MetaData()

runs = sa.Table(
    "runs",
    metadata,
    sa.Column("run_id", sa.String(64), primary_key=True),
    sa.Column("scenario", sa.String(16), nullable=False),
    sa.Column("year", sa.Integer, nullable=False),
    sa.Column("dataset", sa.Text, nullable=False),
    sa.Column("building_fingerprint", sa.Text, nullable=False),
    sa.Column("code_version", sa.Text, nullable=False),
    sa.Column("config", sa.JSON, nullable=False),
    sa.Column("status", sa.String(16), nullable=False),
    sa.Column("last_step", sa.Integer, nullable=True),
    sa.Column("create_hash", sa.String(64), nullable=False),
    sa.Column("created_utc_us", sa.BigInteger, nullable=False),
    sa.Column("updated_utc_us", sa.BigInteger, nullable=False),
    sa.Index("ix_runs_scenario_year", "scenario", "year"),
)

steps = sa.Table(
    "steps",
    metadata,
    sa.Column("run_id", sa.String(64), sa.ForeignKey("runs.run_id", ondelete="CASCADE"),
              primary_key=True),
    sa.Column("step", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("time_utc_us", sa.BigInteger, nullable=False),
    sa.Column("warmup", sa.Boolean, nullable=False),
    sa.Column("content_hash", sa.String(64), nullable=False),
    # measured at k
    sa.Column("theta_degc", sa.LargeBinary, nullable=False),
    sa.Column("e_bat_kwh", sa.Float, nullable=False),
    sa.Column("theta_air_degc", sa.Float, nullable=False),
    sa.Column("p_dem_kw", sa.Float, nullable=False),
    sa.Column("p_server_kw", sa.LargeBinary, nullable=False),
    sa.Column("p_pv_kw", sa.Float, nullable=False),
    sa.Column("tod_h", sa.Float, nullable=False),
    sa.Column("dow", sa.Integer, nullable=False),
    # decided at k
    sa.Column("q_heat_kw", sa.LargeBinary, nullable=False),
    sa.Column("q_cool_kw", sa.LargeBinary, nullable=False),
    sa.Column("p_bat_kw", sa.Float, nullable=False),
    sa.Column("p_chp_kw", sa.Float, nullable=False),
    sa.Column("p_grid_kw", sa.Float, nullable=False),
    sa.Column("delivered", sa.JSON, nullable=True),
    sa.Column("next_move", sa.JSON, nullable=True),   # migration 0003
    # predictions
    sa.Column("x_hat_next_degc", sa.LargeBinary, nullable=False),
    sa.Column("eps_tilde_0", sa.LargeBinary, nullable=False),
    sa.Column("residual_prev", sa.LargeBinary, nullable=True),
    sa.Column("model_name", sa.Text, nullable=True),
    sa.Column("model_version", sa.Integer, nullable=True),
    # solver
    sa.Column("solver", sa.Text, nullable=True),
    sa.Column("solver_status", sa.Text, nullable=True),
    sa.Column("solve_time_s", sa.Float, nullable=True),
    sa.Column("solver_iterations", sa.Integer, nullable=True),
    sa.Column("objective", sa.Float, nullable=True),
    sa.Column("cost_terms", sa.JSON, nullable=False),
    sa.Column("degraded", sa.JSON, nullable=False),
    sa.Index("ix_steps_run_time", "run_id", "time_utc_us"),
)

# ε̃(n|k) over the horizon: ~3.5 kB a step, 4× the rest of the record. Kept out of ``steps`` so
# that scans for columns and training never page through it (in SQLite a wide row would
# fill a page on its own). No foreign key to ``steps``: the store writes both in one
# transaction, and PostgreSQL's per-row FK check would use a plan cached while ``steps`` was
# small (a sequential scan per inserted row: measured 5× slower year writes).
step_horizons = sa.Table(
    "step_horizons",
    metadata,
    sa.Column("run_id", sa.String(64), primary_key=True),
    sa.Column("step", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("eps_tilde_horizon", sa.LargeBinary, nullable=False),
    sa.Column("eps_tilde_horizon_rows", sa.Integer, nullable=False),
)
