"""Alembic environment: runs migrations on the connection ``registry.migrate`` hands over.

``registry.migrate.upgrade`` takes the cross-process lock (a file lock for
SQLite, ``pg_advisory_lock`` for PostgreSQL) and passes its locked connection in
``config.attributes["connection"]``. Run through the ``alembic`` command
(``alembic -c alembic.ini revision --autogenerate``), this file builds its own
engine from ``CORAL_DATABASE_URL`` / the settings, without the lock.
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection

from registry.db import make_engine
from registry.models import Base

config = context.config
target_metadata = Base.metadata


def _configure(connection: Connection) -> None:
    sqlite = connection.dialect.name == "sqlite"
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        compare_type=True,
        # SQLite cannot ALTER most things: later migrations rebuild tables in batch mode.
        render_as_batch=sqlite,
        # registry.db emits its own BEGIN on SQLite, so its DDL is transactional too:
        # a failed migration leaves the previous schema, never half of the new one.
        transactional_ddl=True,
    )


def run_migrations_offline() -> None:
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    url = config.get_main_option("sqlalchemy.url")
    if not url:
        from registry.settings import Settings

        url = Settings().database_url
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            _configure(conn)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
