"""One watchdog per database: a named lease row (holder, expiry) that one process at a time holds, and
the escalations sent per alarm stored with the alarm, so a re-notification is sent once whichever worker
or instance runs the watchdog (and across a hand-over).

Revision ID: 0006
Revises: 0005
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
        "leases",
        sa.Column("name", sa.String(40), primary_key=True),
        sa.Column("holder", sa.String(160), nullable=True),
        sa.Column("expires_at", sa.DateTime(), nullable=True),
    )
    with op.batch_alter_table("alarms") as batch:
        batch.add_column(sa.Column("escalations", sa.Integer(), nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("alarms") as batch:
        batch.drop_column("escalations")
    op.drop_table("leases")
