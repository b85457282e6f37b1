"""machine states: one state per simulated machine across processes; audit rows say what they record

A simulated machine built afresh per process showed every API process and worker a different
machine (the page always at the reference). Its whole state (setting, drift, faults, random
streams) now lives in one row per machine, read and written under the row's lock by every
process. Audit rows gain `event`: 'write' for a run's actuator write (all rows before this
revision), 'fault:*' for an explicit fault injection (a simulated beam knocked off, a
simulated machine put at another setting).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 12:00:00
"""
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0005'
down_revision: str | None = '0004'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        'machine_states',
        sa.Column('machine', sa.String(length=128), nullable=False),
        sa.Column('backend', sa.String(length=64), nullable=False),
        sa.Column('state', sa.Text(), nullable=True),
        sa.Column('version', sa.BigInteger(), nullable=False),
        sa.Column('updated_at', sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint('machine', name=op.f('pk_machine_states')),
    )
    with op.batch_alter_table('audit_events', schema=None) as batch_op:
        batch_op.add_column(sa.Column('event', sa.String(length=32), server_default='write', nullable=False))


def downgrade() -> None:
    with op.batch_alter_table('audit_events', schema=None) as batch_op:
        batch_op.drop_column('event')
    op.drop_table('machine_states')
