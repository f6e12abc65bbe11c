"""Engine and sessions for SQLite (the embedded default) and PostgreSQL (pooled, psycopg 3).

SQLite is tuned so that an acknowledged write survives a crash and concurrent
workers queue instead of failing:

* ``journal_mode=WAL``: readers never block the writer, the writer never blocks readers;
* ``synchronous=FULL``: every commit fsyncs the WAL, so a row acknowledged to a
  client survives a power cut (``NORMAL`` would only survive a process crash);
* ``busy_timeout``: a writer waits for the lock instead of raising "database is locked";
* ``foreign_keys=ON``: SQLite ignores foreign keys unless asked;
* pysqlite's own implicit ``BEGIN`` is switched off and we emit ours: plain
  ``BEGIN`` for read sessions, ``BEGIN IMMEDIATE`` for write sessions. A
  deferred transaction that reads and then writes can fail at once with
  SQLITE_BUSY when another writer got there first (no busy wait applies to a
  lock upgrade); taking the write lock up front makes writers queue.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from registry.settings import Settings

SQLITE_BUSY_TIMEOUT_MS = 60_000
WRITE_OPTION = "coral_write"


def sqlite_path(url: str) -> Path | None:
    """The database file of a SQLite URL (None for in-memory or another dialect)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    return Path(u.database)


def _on_sqlite_connect(dbapi_connection: sqlite3.Connection, _record: Any) -> None:
    dbapi_connection.isolation_level = None  # we emit BEGIN ourselves, see module docstring
    cur = dbapi_connection.cursor()
    try:
        # busy_timeout first: the journal_mode switch itself may wait for a lock.
        cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=FULL")
        cur.execute("PRAGMA foreign_keys=ON")
    finally:
        cur.close()


def _on_sqlite_begin(conn: Any) -> None:
    immediate = conn.get_execution_options().get(WRITE_OPTION, False)
    # On the DBAPI connection: through exec_driver_sql this was 8% of a lookup's CPU (py-spy, lookup_scale).
    conn.connection.driver_connection.execute("BEGIN IMMEDIATE" if immediate else "BEGIN")


def make_engine(url: str, *, pool_size: int = 10, max_overflow: int = 0, pool_timeout: float = 30.0) -> Engine:
    """An engine with the pragmas or pool settings this module's docstring explains."""
    backend = make_url(url).get_backend_name()
    if backend == "sqlite":
        path = sqlite_path(url)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000, "check_same_thread": False},
            # Unbounded overflow: writers queueing on the write lock (busy_timeout) each hold a
            # connection; a bounded pool then starved readers into "QueuePool limit reached" 500s
            # under load (benchmarks/load.py, 200 clients). SQLite connections are only file handles.
            pool_size=pool_size,
            max_overflow=-1,  # connections over pool_size are closed on return: pool_size must cover the threads
        )
        event.listen(engine, "connect", _on_sqlite_connect)
        event.listen(engine, "begin", _on_sqlite_begin)
        return engine
    return create_engine(
        url,
        pool_size=pool_size,
        max_overflow=max_overflow,
        pool_timeout=pool_timeout,
        pool_pre_ping=True,
        pool_recycle=1800,
    )


class Database:
    """One engine and two session factories: reads (deferred) and writes (``BEGIN IMMEDIATE`` on SQLite)."""

    def __init__(self, settings: Settings) -> None:
        self.url = settings.database_url
        sqlite = make_url(self.url).get_backend_name() == "sqlite"
        self.engine = make_engine(
            self.url,
            # SQLite: one kept connection per thread (a file handle each). With fewer, every request past
            # pool_size opened and closed a connection and ran the PRAGMAs (py-spy: 17% of a lookup's CPU).
            pool_size=max(settings.db_pool_size, settings.threads) if sqlite else settings.db_pool_size,
            max_overflow=settings.db_max_overflow,
            pool_timeout=settings.db_pool_timeout_seconds,
        )
        self.read_sessions = sessionmaker(bind=self.engine, expire_on_commit=False, autoflush=False)
        self.write_sessions = sessionmaker(
            bind=self.engine.execution_options(**{WRITE_OPTION: True}), expire_on_commit=False, autoflush=False
        )

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self.read_sessions() as session:
            yield session

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A session whose transaction holds the write lock; commits on success, rolls back on error."""
        with self.write_sessions() as session, session.begin():
            yield session

    def dispose(self) -> None:
        self.engine.dispose()
