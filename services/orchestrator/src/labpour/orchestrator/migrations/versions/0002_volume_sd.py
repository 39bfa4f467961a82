"""Inventory volumes carry their uncertainty (standard deviation, mL).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # Rows from before this revision were taken as known exactly (their volume came from the cell's state).
    with op.batch_alter_table("inventory") as batch:
        batch.add_column(sa.Column("volume_sd_ml", sa.Float, nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("inventory") as batch:
        batch.drop_column("volume_sd_ml")
