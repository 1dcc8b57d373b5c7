"""The registry's tables as ``Base.metadata.create_all`` made them before Alembic.

A registry created by that code has these tables and no version table; ``registry.upgrade``
stamps such a database at this revision (its schema is exactly this one) and migrates on.

Revision ID: 0001
Revises:
Create Date: 2026-12-15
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
        "estimator_models",
        sa.Column("name", sa.String(64), primary_key=True),
        sa.Column("created_utc", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "estimator_versions",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("name", sa.String(64), sa.ForeignKey("estimator_models.name"), nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("created_utc", sa.DateTime(timezone=True), nullable=False),
        sa.Column("lineage_json", sa.Text, nullable=False),
        sa.Column("deleted_utc", sa.DateTime(timezone=True), nullable=True),
        sa.UniqueConstraint("name", "version", name="uq_estimator_version"),
    )
    op.create_index("ix_estimator_versions_name", "estimator_versions", ["name"])
    op.create_table(
        "estimator_aliases",
        sa.Column("name", sa.String(64), sa.ForeignKey("estimator_models.name"),
                  primary_key=True),
        sa.Column("alias", sa.String(64), primary_key=True),
        sa.Column("version", sa.Integer, nullable=False),
        sa.Column("updated_utc", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_table(
        "estimator_alias_events",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("alias", sa.String(64), nullable=False),
        sa.Column("from_version", sa.Integer, nullable=True),
        sa.Column("to_version", sa.Integer, nullable=False),
        sa.Column("at_utc", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_estimator_alias_events_name", "estimator_alias_events", ["name"])


def downgrade() -> None:
    op.drop_table("estimator_alias_events")
    op.drop_table("estimator_aliases")
    op.drop_index("ix_estimator_versions_name", table_name="estimator_versions")
    op.drop_table("estimator_versions")
    op.drop_table("estimator_models")
