"""Index exact-instruction lookups on (normalized_instruction, backbone_hash, yanked, created_at).

After 0002 added ``(backbone_hash, yanked, created_at, size_bytes)``, SQLite's
planner (without ANALYZE statistics) chose it for ``?instruction=&backbone_hash=``
because it matches two equality terms against the single-column instruction
index's one, and scanned every expert of the backbone: measured with
``benchmarks/lookup_latency.py`` on 10,000 experts, the exact lookup went from
4.4 ms to 11.7 ms median. Three equality columns plus the default sort (newest first) win again, and the composite's
left edge still serves instruction-only filters, so it replaces the old index.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14 06:55:00
"""
from typing import Sequence, Union

from alembic import op


# revision identifiers, used by Alembic.
revision: str = '0003'
down_revision: Union[str, Sequence[str], None] = '0002'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None


def upgrade() -> None:
    """Upgrade schema."""
    with op.batch_alter_table('experts', schema=None) as batch_op:
        batch_op.create_index(
            'ix_experts_instruction_lookup', ['normalized_instruction', 'backbone_hash', 'yanked', 'created_at'], unique=False
        )
        batch_op.drop_index('ix_experts_normalized_instruction')


def downgrade() -> None:
    """Downgrade schema."""
    with op.batch_alter_table('experts', schema=None) as batch_op:
        batch_op.create_index('ix_experts_normalized_instruction', ['normalized_instruction'], unique=False)
        batch_op.drop_index('ix_experts_instruction_lookup')
