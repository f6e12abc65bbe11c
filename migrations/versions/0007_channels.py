"""Release channels: named pointers per (backbone, task), their gates, signed approvals, and the audit log.

Robots used to run "the best expert per task" (latest success rate, then newest), a choice that
moved by itself whenever an evaluation landed or a version was pushed. ``channels`` names the
expert a channel (``stable``, ``canary``, ...) of a task runs; only a promotion, a ``set`` or a
rollback moves it (``registry.crud.channels``):

* ``channel_gates``: per (backbone, channel name), what a promotion requires (``registry.channels``);
* ``expert_signatures``: approvals signed by team keys (``manager.signing``), stored as sent;
* ``channel_events``: who moved which channel, when, from which expert to which and why. Append-only:
  row triggers refuse UPDATE and DELETE (and, on PostgreSQL, TRUNCATE), and the table has no foreign
  keys, so purging an expert never rewrites the history. (``coral restore --force`` therefore cannot
  replace a database that holds channel history: restore into a fresh one.)
* ``channel_state``: one counter, moved by triggers on every write to ``channels`` and ``channel_gates``
  in the writing transaction, like ``catalog_state`` (0006). Watching robots wait for it to move
  (``registry.channel_watch``); it is separate from the catalog's generation so that evaluations and
  uploads, which are frequent, do not wake a fleet of watchers.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17 09:00:00
"""
from typing import Sequence, Union

from alembic import op
import sqlalchemy as sa


# revision identifiers, used by Alembic.
revision: str = '0007'
down_revision: Union[str, Sequence[str], None] = '0006'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

BUMPED_BY = ("channels", "channel_gates")
EVENTS = ("INSERT", "UPDATE", "DELETE")
BUMP = "UPDATE channel_state SET generation = generation + 1 WHERE id = 1"
APPEND_ONLY = "channel_events is append-only: the history of channel moves is never changed or deleted"


def upgrade() -> None:
    """Upgrade schema."""
    op.create_table('channel_events',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('backbone_hash', sa.String(length=64), nullable=False),
    sa.Column('name', sa.String(length=64), nullable=False),
    sa.Column('normalized_instruction', sa.String(length=2000), nullable=False),
    sa.Column('task_instruction', sa.Text(), nullable=False),
    sa.Column('action', sa.String(length=16), nullable=False),
    sa.Column('from_expert_id', sa.Integer(), nullable=True),
    sa.Column('from_sha256', sa.String(length=64), nullable=True),
    sa.Column('to_expert_id', sa.Integer(), nullable=True),
    sa.Column('to_sha256', sa.String(length=64), nullable=True),
    sa.Column('actor', sa.String(length=200), nullable=False),
    sa.Column('reason', sa.Text(), nullable=True),
    sa.Column('gate', sa.JSON(), nullable=True),
    sa.Column('signature_key_id', sa.String(length=16), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_channel_events'))
    )
    with op.batch_alter_table('channel_events', schema=None) as batch_op:
        batch_op.create_index('ix_channel_events_backbone', ['backbone_hash', 'id'], unique=False)
        batch_op.create_index('ix_channel_events_channel', ['backbone_hash', 'name', 'normalized_instruction', 'id'], unique=False)

    op.create_table('channel_state',
    sa.Column('id', sa.Integer(), autoincrement=False, nullable=False),
    sa.Column('generation', sa.BigInteger(), server_default='0', nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_channel_state'))
    )
    op.create_table('channel_gates',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('backbone_hash', sa.String(length=64), nullable=False),
    sa.Column('name', sa.String(length=64), nullable=False),
    sa.Column('suite', sa.String(length=200), nullable=True),
    sa.Column('min_episodes', sa.Integer(), nullable=True),
    sa.Column('min_success_rate', sa.Float(), nullable=True),
    sa.Column('min_gain', sa.Float(), nullable=True),
    sa.Column('confidence', sa.Float(), nullable=False),
    sa.Column('require_signature', sa.Boolean(), server_default=sa.false(), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('updated_by', sa.String(length=200), nullable=True),
    sa.ForeignKeyConstraint(['backbone_hash'], ['backbones.hash'], name=op.f('fk_channel_gates_backbone_hash_backbones'), ondelete='RESTRICT'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_channel_gates')),
    sa.UniqueConstraint('backbone_hash', 'name', name=op.f('uq_channel_gates_backbone_hash_name'))
    )
    op.create_table('expert_signatures',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('expert_id', sa.Integer(), nullable=False),
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('channel', sa.String(length=64), nullable=False),
    sa.Column('signed_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('key_id', sa.String(length=16), nullable=False),
    sa.Column('public_key', sa.String(length=64), nullable=False),
    sa.Column('payload', sa.Text(), nullable=False),
    sa.Column('signature', sa.String(length=100), nullable=False),
    sa.Column('uploader', sa.String(length=200), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['expert_id'], ['experts.id'], name=op.f('fk_expert_signatures_expert_id_experts'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_expert_signatures')),
    sa.UniqueConstraint('signature', name=op.f('uq_expert_signatures_signature'))
    )
    with op.batch_alter_table('expert_signatures', schema=None) as batch_op:
        batch_op.create_index('ix_expert_signatures_expert_id', ['expert_id', 'id'], unique=False)

    op.create_table('channels',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('backbone_hash', sa.String(length=64), nullable=False),
    sa.Column('name', sa.String(length=64), nullable=False),
    sa.Column('normalized_instruction', sa.String(length=2000), nullable=False),
    sa.Column('task_instruction', sa.Text(), nullable=False),
    sa.Column('expert_id', sa.Integer(), nullable=True),
    sa.Column('signature_id', sa.Integer(), nullable=True),
    sa.Column('revision', sa.Integer(), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('updated_by', sa.String(length=200), nullable=True),
    sa.ForeignKeyConstraint(['backbone_hash'], ['backbones.hash'], name=op.f('fk_channels_backbone_hash_backbones'), ondelete='RESTRICT'),
    sa.ForeignKeyConstraint(['expert_id'], ['experts.id'], name=op.f('fk_channels_expert_id_experts'), ondelete='SET NULL'),
    sa.ForeignKeyConstraint(['signature_id'], ['expert_signatures.id'], name=op.f('fk_channels_signature_id_expert_signatures'), ondelete='SET NULL'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_channels')),
    sa.UniqueConstraint('backbone_hash', 'name', 'normalized_instruction', name=op.f('uq_channels_backbone_hash_name_normalized_instruction'))
    )
    with op.batch_alter_table('channels', schema=None) as batch_op:
        batch_op.create_index('ix_channels_expert_id', ['expert_id'], unique=False)

    op.execute("INSERT INTO channel_state (id, generation) VALUES (1, 1)")
    if op.get_bind().dialect.name == "postgresql":
        # Once per transaction, as coral_bump_generation (0006) does for the catalog.
        op.execute(
            "CREATE FUNCTION coral_bump_channel_generation() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
            "IF current_setting('coral.channel_generation_bumped_by', true) IS DISTINCT FROM txid_current()::text THEN "
            f"{BUMP}; "
            "PERFORM set_config('coral.channel_generation_bumped_by', txid_current()::text, true); "
            "END IF; RETURN NULL; END $$"
        )
        for table in BUMPED_BY:
            op.execute(
                f"CREATE TRIGGER coral_channel_generation_{table} AFTER INSERT OR UPDATE OR DELETE OR TRUNCATE ON {table} "
                "FOR EACH STATEMENT EXECUTE FUNCTION coral_bump_channel_generation()"
            )
        op.execute(
            "CREATE FUNCTION coral_channel_events_append_only() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
            f"RAISE EXCEPTION '{APPEND_ONLY}' USING ERRCODE = 'integrity_constraint_violation'; END $$"
        )
        # Row triggers, so that a DELETE matching no row (an empty table) is no violation.
        op.execute(
            "CREATE TRIGGER coral_channel_events_append_only BEFORE UPDATE OR DELETE ON channel_events "
            "FOR EACH ROW EXECUTE FUNCTION coral_channel_events_append_only()"
        )
        op.execute(
            "CREATE TRIGGER coral_channel_events_no_truncate BEFORE TRUNCATE ON channel_events "
            "FOR EACH STATEMENT EXECUTE FUNCTION coral_channel_events_append_only()"
        )
    else:
        for table in BUMPED_BY:
            for event in EVENTS:
                op.execute(
                    f"CREATE TRIGGER coral_channel_generation_{table}_{event.lower()} AFTER {event} ON {table} "
                    f"BEGIN {BUMP}; END"
                )
        for event in ("UPDATE", "DELETE"):
            op.execute(
                f"CREATE TRIGGER coral_channel_events_no_{event.lower()} BEFORE {event} ON channel_events "
                f"BEGIN SELECT RAISE(ABORT, '{APPEND_ONLY}'); END"
            )


def downgrade() -> None:
    """Downgrade schema."""
    if op.get_bind().dialect.name == "postgresql":
        for table in BUMPED_BY:
            op.execute(f"DROP TRIGGER IF EXISTS coral_channel_generation_{table} ON {table}")
        op.execute("DROP TRIGGER IF EXISTS coral_channel_events_append_only ON channel_events")
        op.execute("DROP TRIGGER IF EXISTS coral_channel_events_no_truncate ON channel_events")
        op.execute("DROP FUNCTION IF EXISTS coral_bump_channel_generation()")
        op.execute("DROP FUNCTION IF EXISTS coral_channel_events_append_only()")
    else:
        for table in BUMPED_BY:
            for event in EVENTS:
                op.execute(f"DROP TRIGGER IF EXISTS coral_channel_generation_{table}_{event.lower()}")
        for event in ("update", "delete"):
            op.execute(f"DROP TRIGGER IF EXISTS coral_channel_events_no_{event}")
    with op.batch_alter_table('channels', schema=None) as batch_op:
        batch_op.drop_index('ix_channels_expert_id')

    op.drop_table('channels')
    with op.batch_alter_table('expert_signatures', schema=None) as batch_op:
        batch_op.drop_index('ix_expert_signatures_expert_id')

    op.drop_table('expert_signatures')
    op.drop_table('channel_gates')
    op.drop_table('channel_state')
    with op.batch_alter_table('channel_events', schema=None) as batch_op:
        batch_op.drop_index('ix_channel_events_channel')
        batch_op.drop_index('ix_channel_events_backbone')

    op.drop_table('channel_events')
