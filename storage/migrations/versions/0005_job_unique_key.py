"""jobs.unique_key: at most one job per key (one export job per material, format, version)

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-24 05:10:00.000000

The existing export jobs get their key: of each (material, format, version) the one a GET
served before (the newest succeeded, else the newest queued or running, else the newest);
the others keep none.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

import storage.models

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None

_RANK = {"succeeded": 0, "queued": 1, "running": 1}


def upgrade() -> None:
    op.add_column('jobs', sa.Column('unique_key', sa.String(length=200), nullable=True))
    op.create_index('uq_jobs_unique_key', 'jobs', ['unique_key'], unique=True)
    jobs = sa.table('jobs', sa.column('id', sa.String), sa.column('kind', sa.String),
                    sa.column('params', sa.JSON), sa.column('state', sa.String),
                    sa.column('created_at', storage.models.UTCDateTime(timezone=True)),
                    sa.column('unique_key', sa.String))
    conn = op.get_bind()
    best: dict[str, tuple[int, float, str]] = {}
    rows = conn.execute(sa.select(jobs.c.id, jobs.c.params, jobs.c.state, jobs.c.created_at)
                        .where(jobs.c.kind == 'export'))
    for jid, params, state, created in rows:
        p = params or {}
        key = f"export/{p.get('material')}/{p.get('format')}/v{p.get('version')}"
        # succeeded first, then live, then any; the newest of a rank
        rank = (_RANK.get(str(state), 2), -created.timestamp() if created else 0.0, jid)
        if key not in best or rank < best[key]:
            best[key] = rank
    for key, (_r, _c, jid) in best.items():
        conn.execute(sa.update(jobs).where(jobs.c.id == jid).values(unique_key=key))


def downgrade() -> None:
    op.drop_index('uq_jobs_unique_key', table_name='jobs')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_column('unique_key')
