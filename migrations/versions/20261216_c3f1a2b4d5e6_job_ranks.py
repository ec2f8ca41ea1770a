"""job ranks: data-parallel training jobs (rank 0's rendezvous address, ranks 1..N-1 and their leases)

Revision ID: c3f1a2b4d5e6
Revises: b7e4c1a9d2f3
Create Date: 2026-12-16 09:00:00.000000
"""

from alembic import op
import sqlalchemy as sa


revision = 'c3f1a2b4d5e6'
down_revision = 'b7e4c1a9d2f3'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('rendezvous', sa.String(length=128), nullable=True))
    op.create_table(
        'job_ranks',
        sa.Column('job_id', sa.String(length=36), nullable=False),
        sa.Column('rank', sa.Integer(), nullable=False),
        sa.Column('status', sa.String(length=16), nullable=False),
        sa.Column('worker', sa.String(length=128), nullable=True),
        sa.Column('heartbeat_at', sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_job_ranks_job_id_jobs'), ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('job_id', 'rank', name=op.f('pk_job_ranks')),
    )


def downgrade() -> None:
    op.drop_table('job_ranks')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_column('rendezvous')
