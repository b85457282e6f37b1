"""transitions: the commanded settings beside the read-backs

A read-back can be stale (FERMI July 2020: ~30 % of steps); the env applies each action to
the last *commanded* setting. Agents that track commands must resume and train offline on
the commands, so every recorded step stores the normalised command before and after the
action and the raw set-point sent. Rows recorded before this revision (and imported
datasets without commands) keep NULL: they are learned from by their read-backs.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16 10:00:00
"""
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0004'
down_revision: str | None = '0003'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('transitions', schema=None) as batch_op:
        batch_op.add_column(sa.Column('command', sa.LargeBinary(), nullable=True))
        batch_op.add_column(sa.Column('next_command', sa.LargeBinary(), nullable=True))
        batch_op.add_column(sa.Column('commanded_raw', sa.LargeBinary(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('transitions', schema=None) as batch_op:
        batch_op.drop_column('commanded_raw')
        batch_op.drop_column('next_command')
        batch_op.drop_column('command')
