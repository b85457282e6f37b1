"""runs.queued_at: a machine's runs take it in the order they were queued, not created

The line of a machine was its runs' ids; a training resumed after a correction was queued kept its
old id and went first, so the correction waited behind a training queued after it. `queued_at` is
set when a run is created and again when it is resumed; rows before this revision get their
`created_at`.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-25 12:00:00
"""
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0008'
down_revision: str | None = '0007'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('runs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('queued_at', sa.DateTime(timezone=True), nullable=True))
    op.execute("UPDATE runs SET queued_at = created_at WHERE queued_at IS NULL")
    with op.batch_alter_table('runs', schema=None) as batch_op:
        batch_op.alter_column('queued_at', existing_type=sa.DateTime(timezone=True), nullable=False)
        batch_op.create_index('ix_runs_machine_line', ['machine', 'status', 'queued_at'])


def downgrade() -> None:
    with op.batch_alter_table('runs', schema=None) as batch_op:
        batch_op.drop_index('ix_runs_machine_line')
        batch_op.drop_column('queued_at')
