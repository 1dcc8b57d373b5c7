"""The trend log (issue 29 item 7): table trend_samples.

One row per gateway, point and sampling instant: the value (null: never read), its quality
and when it was read. The primary key makes a retried batch store nothing twice; the index
on point + time serves ``GET /trends`` of one point over a range.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "trend_samples",
        sa.Column("gateway", sa.String(128), primary_key=True),
        sa.Column("point", sa.String(128), primary_key=True),
        sa.Column("time_utc_us", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("value", sa.Float, nullable=True),
        sa.Column("quality", sa.String(16), nullable=False),
        sa.Column("read_utc_us", sa.BigInteger, nullable=True),
    )
    op.create_index("ix_trend_samples_point_time", "trend_samples", ["point", "time_utc_us"])


def downgrade() -> None:
    op.drop_index("ix_trend_samples_point_time", table_name="trend_samples")
    op.drop_table("trend_samples")
