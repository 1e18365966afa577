"""rigs and upload state

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13 16:51:11.691782
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

import storage.models

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('rigs',
    sa.Column('id', sa.String(length=128), nullable=False),
    sa.Column('kind', sa.String(length=16), nullable=False),
    sa.Column('created_at', storage.models.UTCDateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id')
    )
    op.create_table('rig_versions',
    sa.Column('rig_id', sa.String(length=128), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('calibration', sa.JSON(), nullable=False),
    sa.Column('created_at', storage.models.UTCDateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['rig_id'], ['rigs.id'], ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('rig_id', 'version')
    )
    with op.batch_alter_table('capture_files', schema=None) as batch_op:
        batch_op.add_column(sa.Column('problems', sa.JSON(), nullable=False, server_default='[]'))
        batch_op.add_column(sa.Column('completed_at', storage.models.UTCDateTime(timezone=True), nullable=True))

    with op.batch_alter_table('captures', schema=None) as batch_op:
        batch_op.add_column(sa.Column('rig_id', sa.String(length=128), nullable=True))
        batch_op.add_column(sa.Column('rig_version', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('total_bytes', sa.BigInteger(), nullable=False, server_default='0'))


def downgrade() -> None:
    with op.batch_alter_table('captures', schema=None) as batch_op:
        batch_op.drop_column('total_bytes')
        batch_op.drop_column('rig_version')
        batch_op.drop_column('rig_id')

    with op.batch_alter_table('capture_files', schema=None) as batch_op:
        batch_op.drop_column('completed_at')
        batch_op.drop_column('problems')

    op.drop_table('rig_versions')
    op.drop_table('rigs')
