"""audit events of every kind: promotions, schedules and key changes, besides actuator writes and faults

Only actuator writes (and injected faults) were audited; who promoted a policy (forced or not), who
created or deleted a schedule and who created or revoked a key was nowhere. Such an event has no raw
setting and a key change no machine, so `machine`, `old_raw` and `new_raw` become nullable, and
`details` (JSON) says what changed (policy ids, verification, schedule, key name and role). Rows
written before this revision are unchanged.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15 20:30:00
"""
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0006'
down_revision: str | None = '0005'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('audit_events', schema=None) as batch_op:
        batch_op.add_column(sa.Column('details', sa.JSON(), nullable=True))
        batch_op.alter_column('machine', existing_type=sa.String(length=128), nullable=True)
        batch_op.alter_column('old_raw', existing_type=sa.JSON(), nullable=True)
        batch_op.alter_column('new_raw', existing_type=sa.JSON(), nullable=True)


def downgrade() -> None:
    # events without a machine or a setting cannot be kept under the old schema
    op.execute("DELETE FROM audit_events WHERE machine IS NULL OR old_raw IS NULL OR new_raw IS NULL")
    with op.batch_alter_table('audit_events', schema=None) as batch_op:
        batch_op.alter_column('new_raw', existing_type=sa.JSON(), nullable=False)
        batch_op.alter_column('old_raw', existing_type=sa.JSON(), nullable=False)
        batch_op.alter_column('machine', existing_type=sa.String(length=128), nullable=False)
        batch_op.drop_column('details')
