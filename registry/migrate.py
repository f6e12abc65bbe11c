"""Apply the Alembic migrations exactly once, even when many workers or replicas start together.

Every process that starts (``coral serve``, each uvicorn worker, ``coral db
upgrade``) calls :func:`upgrade`. The first one to take the lock migrates; the
others wait on the lock, then find the database at head and do nothing:

* SQLite: an exclusive ``flock`` on ``<db file>.migrate.lock`` beside the database;
* PostgreSQL: ``pg_advisory_lock`` held on the migrating connection itself.

Each migration runs inside one transaction on both backends (PostgreSQL and
SQLite have transactional DDL), so a crash mid-upgrade leaves the previous schema.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from filelock import FileLock
from sqlalchemy import Connection, text

import migrations
from registry.db import make_engine, sqlite_path

# __path__, not __file__: an editable install made before migrations/ had an __init__ maps it as a namespace.
MIGRATIONS_DIR = Path(next(iter(migrations.__path__))).resolve()
#: An arbitrary constant naming "the CORAL schema migration" among advisory locks.
PG_LOCK_KEY = 0x0C0A1_5C4E


def alembic_config(url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
    assert head is not None
    return head


def _current(conn: Connection) -> str | None:
    return MigrationContext.configure(conn).get_current_revision()


def current_revision(url: str) -> str | None:
    """The revision the database is at (None: never migrated)."""
    engine = make_engine(url, pool_size=1, max_overflow=0)
    try:
        with engine.connect() as conn:
            return _current(conn)
    finally:
        engine.dispose()


@contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(path):
        yield


@contextmanager
def _pg_lock(conn: Connection) -> Iterator[None]:
    conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": PG_LOCK_KEY})
    conn.commit()
    try:
        yield
    finally:
        conn.rollback()
        conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": PG_LOCK_KEY})
        conn.commit()


def upgrade(url: str, revision: str = "head") -> tuple[str | None, str | None]:
    """Migrate ``url`` to ``revision`` under the lock; returns (revision before, revision after)."""
    engine = make_engine(url, pool_size=1, max_overflow=0)
    db_file = sqlite_path(url)
    try:
        with engine.connect() as conn:
            lock = _file_lock(db_file.with_name(db_file.name + ".migrate.lock")) if db_file else None
            if lock is None and conn.dialect.name == "postgresql":
                lock = _pg_lock(conn)
            with lock if lock is not None else _nothing():
                before = _current(conn)
                conn.commit()
                if before != head_revision() or revision != "head":
                    cfg = alembic_config(url)
                    cfg.attributes["connection"] = conn
                    command.upgrade(cfg, revision)
                    conn.commit()
                after = _current(conn)
                conn.commit()
                return before, after
    finally:
        engine.dispose()


@contextmanager
def _nothing() -> Iterator[None]:
    yield
