"""Alarms (issue 30 item 1): tables alarms and alarm_conditions.

``alarms``: one row per alarm (rule, subject, source, severity, text, start, end, who
acknowledged and when). ``alarm_conditions``: the last state of each rule on each subject
and source (since when it holds, the last record judged, the open alarm), which lets the
datastore judge a new batch without reading history.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "alarms",
        sa.Column("alarm_id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("rule", sa.String(32), nullable=False),
        sa.Column("subject", sa.String(128), nullable=False),
        sa.Column("source", sa.String(140), nullable=False),
        sa.Column("run_id", sa.String(64), nullable=True),
        sa.Column("severity", sa.String(16), nullable=False),
        sa.Column("text", sa.Text, nullable=False),
        sa.Column("start_utc_us", sa.BigInteger, nullable=False),
        sa.Column("since_utc_us", sa.BigInteger, nullable=False),
        sa.Column("end_utc_us", sa.BigInteger, nullable=True),
        sa.Column("acked_by", sa.String(64), nullable=True),
        sa.Column("acked_utc_us", sa.BigInteger, nullable=True),
    )
    op.create_index("ix_alarms_end", "alarms", ["end_utc_us"])
    op.create_index("ix_alarms_run", "alarms", ["run_id"])
    op.create_table(
        "alarm_conditions",
        sa.Column("rule", sa.String(32), primary_key=True),
        sa.Column("subject", sa.String(128), primary_key=True),
        sa.Column("source", sa.String(140), primary_key=True),
        sa.Column("since_utc_us", sa.BigInteger, nullable=True),
        sa.Column("last_utc_us", sa.BigInteger, nullable=False),
        sa.Column("alarm_id", sa.Integer, nullable=True),
    )


def downgrade() -> None:
    op.drop_table("alarm_conditions")
    op.drop_index("ix_alarms_run", table_name="alarms")
    op.drop_index("ix_alarms_end", table_name="alarms")
    op.drop_table("alarms")
