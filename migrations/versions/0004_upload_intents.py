"""Upload intents: uploads record themselves so that ``coral gc`` on any host keeps their blobs.

One row per upload in flight (``registry.intents``): inserted before streaming,
given the sha256 before the blob is stored, deleted in the transaction that
commits the expert row. ``coral gc`` never deletes a blob with a live intent and
removes intents past ``expires_at`` (their uploader crashed). Not catalog
content: backups do not archive the table.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-14 09:30:00
"""
from typing import Sequence, Union

from alembic import op
import sqlalchemy as sa


# revision identifiers, used by Alembic.
revision: str = '0004'
down_revision: Union[str, Sequence[str], None] = '0003'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    """Upgrade schema."""
    op.create_table('upload_intents',
    sa.Column('id', sa.String(length=32), nullable=False),
    sa.Column('sha256', sa.String(length=64), nullable=True),
    sa.Column('host', sa.String(length=255), nullable=False),
    sa.Column('pid', sa.Integer(), nullable=False),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('expires_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_upload_intents'))
    )
    with op.batch_alter_table('upload_intents', schema=None) as batch_op:
        batch_op.create_index('ix_upload_intents_expires_at', ['expires_at'], unique=False)
        batch_op.create_index('ix_upload_intents_sha256', ['sha256'], unique=False)


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table('upload_intents', schema=None) as batch_op:
        batch_op.drop_index('ix_upload_intents_sha256')
        batch_op.drop_index('ix_upload_intents_expires_at')
    op.drop_table('upload_intents')
