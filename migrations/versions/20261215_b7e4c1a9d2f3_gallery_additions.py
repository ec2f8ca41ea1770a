"""gallery additions: what API processes embedded into a model's gallery after its index was built

Revision ID: b7e4c1a9d2f3
Revises: 96ced8ec5e0f
Create Date: 2026-12-15 09:00:00.000000
"""

from alembic import op
import sqlalchemy as sa


revision = 'b7e4c1a9d2f3'
down_revision = '96ced8ec5e0f'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'gallery_additions',
        sa.Column('id', sa.BigInteger().with_variant(sa.Integer(), 'sqlite'), autoincrement=True, nullable=False),
        sa.Column('model_id', sa.String(length=36), nullable=False),
        sa.Column('after_seq', sa.BigInteger(), nullable=False),
        sa.Column('last_seq', sa.BigInteger(), nullable=False),
        sa.Column('count', sa.Integer(), nullable=False),
        sa.Column('vectors', sa.String(length=64), nullable=False),
        sa.Column('rows', sa.String(length=64), nullable=False),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(['model_id'], ['models.id'], name=op.f('fk_gallery_additions_model_id_models'),
                                ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id', name=op.f('pk_gallery_additions')),
        sa.UniqueConstraint('model_id', 'after_seq', name=op.f('uq_gallery_additions_model_id')),
    )


def downgrade() -> None:
    op.drop_table('gallery_additions')
