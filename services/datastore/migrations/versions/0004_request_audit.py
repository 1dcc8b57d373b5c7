"""The request audit trail (issue 28 item 6): table request_audit.

One row per state-changing request of any service: who, which route and resource, when,
the status; never a body, query, header or token.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "request_audit",
        sa.Column("seq", sa.BigInteger().with_variant(sa.Integer, "sqlite"), primary_key=True,
                  autoincrement=True),
        sa.Column("record_id", sa.String(32), nullable=False, unique=True),
        sa.Column("request_id", sa.String(32), nullable=False),
        sa.Column("time_utc_us", sa.BigInteger, nullable=False),
        sa.Column("service", sa.String(64), nullable=False),
        sa.Column("principal", sa.String(64), nullable=False),
        sa.Column("scope", sa.String(16), nullable=True),
        sa.Column("method", sa.String(8), nullable=False),
        sa.Column("route", sa.String(256), nullable=True),
        sa.Column("resource", sa.Text, nullable=False),
        sa.Column("resource_ids", sa.JSON, nullable=False),
        sa.Column("status", sa.Integer, nullable=False),
    )
    op.create_index("ix_request_audit_time", "request_audit", ["time_utc_us", "seq"])
    op.create_index("ix_request_audit_resource", "request_audit", ["resource"])


def downgrade() -> None:
    op.drop_index("ix_request_audit_resource", table_name="request_audit")
    op.drop_index("ix_request_audit_time", table_name="request_audit")
    op.drop_table("request_audit")
