"""The gateway audit trail: table gateway_audit.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "gateway_audit",
        sa.Column("seq", sa.BigInteger().with_variant(sa.Integer, "sqlite"), primary_key=True,
                  autoincrement=True),
        sa.Column("entry_id", sa.String(64), nullable=False, unique=True),
        sa.Column("gateway", sa.String(128), nullable=False),
        sa.Column("time_utc_us", sa.BigInteger, nullable=False),
        sa.Column("device", sa.String(128), nullable=False),
        sa.Column("point", sa.String(128), nullable=False),
        sa.Column("action", sa.String(64), nullable=False),
        sa.Column("requested", sa.Float, nullable=True),
        sa.Column("written", sa.Float, nullable=True),
        sa.Column("readback", sa.Float, nullable=True),
        sa.Column("confirmed", sa.Boolean, nullable=True),
        sa.Column("clamped", sa.Boolean, nullable=False),
        sa.Column("rate_limited", sa.Boolean, nullable=False),
        sa.Column("reason", sa.Text, nullable=False),
        sa.Column("error", sa.Text, nullable=True),
    )
    op.create_index("ix_gateway_audit_gateway_time", "gateway_audit", ["gateway", "time_utc_us"])


def downgrade() -> None:
    op.drop_index("ix_gateway_audit_gateway_time", table_name="gateway_audit")
    op.drop_table("gateway_audit")
