"""Idempotency keys of trainings (issue 26 item 5): one version per key, across restarts.

A training request may carry an ``Idempotency-Key``. Its row here is the claim of the process
that trains it (``owner``, kept alive by ``heartbeat_utc``) and, once the version is
registered, the version it made: a repeat with the same key answers that version instead of
training again. ``request_sha256`` is the canonical request body's hash, so the same key with
another body is refused. No foreign key to the models: the claim comes before the model's
first version exists.

Revision ID: 0003
Revises: 0002
Create Date: 2027-01-20
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "estimator_trainings",
        sa.Column("name", sa.String(64), primary_key=True),
        sa.Column("idempotency_key", sa.String(255), primary_key=True),
        sa.Column("request_sha256", sa.String(64), nullable=False),
        sa.Column("version", sa.Integer, nullable=True),
        sa.Column("owner", sa.String(128), nullable=False),
        sa.Column("created_utc", sa.DateTime(timezone=True), nullable=False),
        sa.Column("heartbeat_utc", sa.DateTime(timezone=True), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("estimator_trainings")
