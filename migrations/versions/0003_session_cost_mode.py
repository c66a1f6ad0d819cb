"""Session cost mode: tracking (offset-free, the default) or paper.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("cost_mode", sa.String(10), nullable=False, server_default="tracking"))


def downgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("cost_mode")
