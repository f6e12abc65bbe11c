"""The catalog's generation: one counter the database moves on every change, for caches keyed by it.

``GET /experts`` at 100,000 experts (``benchmarks/lookup_scale.py``) spent most of a filtered
page or a cursor page counting the ~40,000 matches again for every request, although the
catalog changes far less often than it is read. ``catalog_state.generation`` says when it
changed: triggers add one to it in the transaction of every INSERT, UPDATE or DELETE on
``experts``, ``expert_tags``, ``evaluations`` and ``backbones``. A reader that reads generation
*g* inside its snapshot (SQLite: one transaction; PostgreSQL READ COMMITTED: read *g* first,
the data after, so the data is as new as *g* or newer) can keep what it computed under *g*
(``registry.catalog_cache``).

Triggers, not application code, so that every writer moves it: the API, ``coral fsck --repair``,
``coral restore``, a hand-written SQL ``UPDATE``. SQLite has row triggers only (one small update
per changed row, microseconds); PostgreSQL gets statement triggers calling one function, which
bumps once per transaction (a transaction-local setting remembers it did). The counter row is
locked by the first write of a transaction until it commits, so writers of the catalog commit
one after another on PostgreSQL, as they already do on SQLite.

A later migration that makes Alembic's batch mode *recreate* one of the four tables on SQLite
drops that table's triggers with it: create them again there (``tests/registry/test_catalog_cache.py``
checks every table moves the generation).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15 12:20:00
"""
from typing import Sequence, Union

from alembic import op
import sqlalchemy as sa


# revision identifiers, used by Alembic.
revision: str = '0006'
down_revision: Union[str, Sequence[str], None] = '0005'
branch_labels: Union[str, Sequence[str], None] = None
depends_on: Union[str, Sequence[str], None] = None

TABLES = ("experts", "expert_tags", "evaluations", "backbones")
EVENTS = ("INSERT", "UPDATE", "DELETE")
BUMP = "UPDATE catalog_state SET generation = generation + 1 WHERE id = 1"


def upgrade() -> None:
    """Upgrade schema."""
    op.create_table(
        'catalog_state',
        sa.Column('id', sa.Integer(), autoincrement=False, nullable=False),
        sa.Column('generation', sa.BigInteger(), server_default='0', nullable=False),
        sa.PrimaryKeyConstraint('id'),
    )
    op.execute("INSERT INTO catalog_state (id, generation) VALUES (1, 1)")
    if op.get_bind().dialect.name == "postgresql":
        # Once per transaction: the statement triggers of a bulk insert (an executemany, `coral restore`)
        # otherwise update the one row once per statement, and PostgreSQL then walks a chain of row versions
        # that grows with every update (a 100,000-row copy went from seconds to many minutes).
        op.execute(
            "CREATE FUNCTION coral_bump_generation() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
            "IF current_setting('coral.generation_bumped_by', true) IS DISTINCT FROM txid_current()::text THEN "
            f"{BUMP}; "
            "PERFORM set_config('coral.generation_bumped_by', txid_current()::text, true); "
            "END IF; RETURN NULL; END $$"
        )
        for table in TABLES:
            op.execute(
                f"CREATE TRIGGER coral_generation_{table} AFTER INSERT OR UPDATE OR DELETE OR TRUNCATE ON {table} "
                "FOR EACH STATEMENT EXECUTE FUNCTION coral_bump_generation()"
            )
    else:
        for table in TABLES:
            for event in EVENTS:
                op.execute(
                    f"CREATE TRIGGER coral_generation_{table}_{event.lower()} AFTER {event} ON {table} "
                    f"BEGIN {BUMP}; END"
                )


def downgrade() -> None:
    """Downgrade schema."""
    if op.get_bind().dialect.name == "postgresql":
        for table in TABLES:
            op.execute(f"DROP TRIGGER IF EXISTS coral_generation_{table} ON {table}")
        op.execute("DROP FUNCTION IF EXISTS coral_bump_generation()")
    else:
        for table in TABLES:
            for event in EVENTS:
                op.execute(f"DROP TRIGGER IF EXISTS coral_generation_{table}_{event.lower()}")
    op.drop_table('catalog_state')
