"""Initial tables: runs, steps and step_horizons.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "runs",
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
    )
    op.create_index("ix_runs_scenario_year", "runs", ["scenario", "year"])
    op.create_table(
        "steps",
        sa.Column("run_id", sa.String(64), sa.ForeignKey("runs.run_id", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("step", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("time_utc_us", sa.BigInteger, nullable=False),
        sa.Column("warmup", sa.Boolean, nullable=False),
        sa.Column("content_hash", sa.String(64), nullable=False),
        sa.Column("theta_degc", sa.LargeBinary, nullable=False),
        sa.Column("e_bat_kwh", sa.Float, nullable=False),
        sa.Column("theta_air_degc", sa.Float, nullable=False),
        sa.Column("p_dem_kw", sa.Float, nullable=False),
        sa.Column("p_server_kw", sa.LargeBinary, nullable=False),
        sa.Column("p_pv_kw", sa.Float, nullable=False),
        sa.Column("tod_h", sa.Float, nullable=False),
        sa.Column("dow", sa.Integer, nullable=False),
        sa.Column("q_heat_kw", sa.LargeBinary, nullable=False),
        sa.Column("q_cool_kw", sa.LargeBinary, nullable=False),
        sa.Column("p_bat_kw", sa.Float, nullable=False),
        sa.Column("p_chp_kw", sa.Float, nullable=False),
        sa.Column("p_grid_kw", sa.Float, nullable=False),
        sa.Column("delivered", sa.JSON, nullable=True),
        sa.Column("x_hat_next_degc", sa.LargeBinary, nullable=False),
        sa.Column("eps_tilde_0", sa.LargeBinary, nullable=False),
        sa.Column("residual_prev", sa.LargeBinary, nullable=True),
        sa.Column("model_name", sa.Text, nullable=True),
        sa.Column("model_version", sa.Integer, nullable=True),
        sa.Column("solver", sa.Text, nullable=True),
        sa.Column("solver_status", sa.Text, nullable=True),
        sa.Column("solve_time_s", sa.Float, nullable=True),
        sa.Column("solver_iterations", sa.Integer, nullable=True),
        sa.Column("objective", sa.Float, nullable=True),
        sa.Column("cost_terms", sa.JSON, nullable=False),
        sa.Column("degraded", sa.JSON, nullable=False),
    )
    op.create_index("ix_steps_run_time", "steps", ["run_id", "time_utc_us"])
    op.create_table(
        "step_horizons",
        sa.Column("run_id", sa.String(64), primary_key=True),
        sa.Column("step", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("eps_tilde_horizon", sa.LargeBinary, nullable=False),
        sa.Column("eps_tilde_horizon_rows", sa.Integer, nullable=False),
    )


def downgrade() -> None:
    op.drop_table("step_horizons")
    op.drop_index("ix_steps_run_time", table_name="steps")
    op.drop_table("steps")
    op.drop_index("ix_runs_scenario_year", table_name="runs")
    op.drop_table("runs")
