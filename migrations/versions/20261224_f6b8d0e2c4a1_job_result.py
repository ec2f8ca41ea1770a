"""job result: what a job made other than a model (an export's files and counts)

Revision ID: f6b8d0e2c4a1
Revises: e5a7c9d1b3f2
Create Date: 2026-12-24 09:00:00.000000
"""

from alembic import op
import sqlalchemy as sa


revision = 'f6b8d0e2c4a1'
down_revision = 'e5a7c9d1b3f2'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('result', sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_column('result')
