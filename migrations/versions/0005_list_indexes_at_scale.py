"""Filtered expert lists at 100,000 experts: tag counts from one index, per-backbone sorts by success and name.

Measured with ``benchmarks/lookup_scale.py --explain`` on 100,000 experts (SQLite and
PostgreSQL), ``GET /experts?backbone_hash=&tag=&sort=&limit=`` spent its time in plans,
not in Python:

* the ``count`` of a tag-filtered list probed ``expert_tags`` once per expert of the
  backbone (42,796 probes: ~20 ms on SQLite; a hash join over both sets on PostgreSQL).
  ``expert_tags`` now repeats its expert's ``backbone_hash`` and ``yanked`` (backfilled
  here; kept in step by ``registry.models``), and ``ix_expert_tags_tag_backbone``
  (tag, backbone_hash, yanked, expert_id) makes that count one covering-index range
  (2.4 ms for 38,544 matches, 0.1 ms for 2,201). It replaces ``ix_expert_tags_tag``,
  whose place it takes as the left edge;
* ``sort=-success_rate`` and ``sort=name`` sorted every match of the backbone before
  taking the first page (96 and 138 ms on SQLite, 108 ms on PostgreSQL).
  ``ix_experts_backbone_success`` (backbone_hash, yanked, coalesce(success_rate, -1.0), id)
  and ``ix_experts_backbone_name`` (backbone_hash, yanked, name, id) give those orders
  directly: 0.2 ms for a page of 50.

SQLite cannot reflect the expression index: a later migration that makes Alembic's batch mode
*recreate* ``experts`` on SQLite must create ``ix_experts_backbone_success`` again (and
``tests/registry/test_list_indexes.py`` checks it exists, since the models == migrations
comparison skips it there).

Like every migration, one transaction (PostgreSQL blocks writes to the two tables while the
indexes build: about a second at 10^5 experts).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15 09:10:00
"""
from typing import Sequence, Union

from alembic import op
import sqlalchemy as sa


# revision identifiers, used by Alembic.
revision: str = '0005'
down_revision: Union[str, Sequence[str], None] = '0004'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table('expert_tags', schema=None) as batch_op:
        batch_op.add_column(sa.Column('backbone_hash', sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column('yanked', sa.Boolean(), server_default=sa.false(), nullable=False))
    op.execute(
        "UPDATE expert_tags SET "
        "backbone_hash = (SELECT experts.backbone_hash FROM experts WHERE experts.id = expert_tags.expert_id), "
        "yanked = (SELECT experts.yanked FROM experts WHERE experts.id = expert_tags.expert_id)"
    )
    with op.batch_alter_table('expert_tags', schema=None) as batch_op:
        batch_op.alter_column('backbone_hash', existing_type=sa.String(length=64), nullable=False)
        batch_op.drop_index('ix_expert_tags_tag')
        batch_op.create_index(
            'ix_expert_tags_tag_backbone', ['tag', 'backbone_hash', 'yanked', 'expert_id'], unique=False
        )
    with op.batch_alter_table('experts', schema=None) as batch_op:
        batch_op.create_index(
            'ix_experts_backbone_success',
            ['backbone_hash', 'yanked', sa.text('coalesce(success_rate, -1.0)'), 'id'],
            unique=False,
        )
        batch_op.create_index('ix_experts_backbone_name', ['backbone_hash', 'yanked', 'name', 'id'], unique=False)


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table('experts', schema=None) as batch_op:
        batch_op.drop_index('ix_experts_backbone_name')
        batch_op.drop_index('ix_experts_backbone_success')
    with op.batch_alter_table('expert_tags', schema=None) as batch_op:
        batch_op.drop_index('ix_expert_tags_tag_backbone')
        batch_op.create_index('ix_expert_tags_tag', ['tag'], unique=False)
        batch_op.drop_column('yanked')
        batch_op.drop_column('backbone_hash')
