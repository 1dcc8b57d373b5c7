"""Alias events indexed by (name, alias, id), the key of every history lookup.

``Registry.alias_history`` and the previous version of an alias both filter one alias of one
model and order by ``id``; the index on ``name`` alone made them scan all of a model's moves.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

from __future__ import annotations

from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_estimator_alias_events_name_alias", "estimator_alias_events",
                    ["name", "alias", "id"])
    op.drop_index("ix_estimator_alias_events_name", table_name="estimator_alias_events")


def downgrade() -> None:
    op.create_index("ix_estimator_alias_events_name", "estimator_alias_events", ["name"])
    op.drop_index("ix_estimator_alias_events_name_alias", table_name="estimator_alias_events")
