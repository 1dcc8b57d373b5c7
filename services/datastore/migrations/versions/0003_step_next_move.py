"""The plan's next move kept with each step record: steps.next_move.

A solver failure at step k+1 applies the move the plan of step k had for k+1. Kept in the
record (not in the controller's memory), that fallback is the same whichever controller
process serves k+1, and after a restart (issue 18).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("steps") as batch:
        batch.add_column(sa.Column("next_move", sa.JSON, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("steps") as batch:
        batch.drop_column("next_move")
