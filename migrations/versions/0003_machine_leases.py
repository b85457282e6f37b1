"""machine leases: the fencing token per machine

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15 17:40:00
"""
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0003'
down_revision: str | None = '0002'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        'machine_leases',
        sa.Column('machine', sa.String(length=128), nullable=False),
        sa.Column('token', sa.BigInteger(), nullable=False),
        sa.Column('holder_run_id', sa.Integer(), nullable=True),
        sa.Column('holder', sa.String(length=256), nullable=True),
        sa.Column('claimed_at', sa.DateTime(timezone=True), nullable=True),
        sa.Column('last_write_at', sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint('machine', name=op.f('pk_machine_leases')),
    )


def downgrade() -> None:
    op.drop_table('machine_leases')
