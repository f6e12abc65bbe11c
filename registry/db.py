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

When the database fails (:func:`database_fault`): a PostgreSQL server that restarts or
refuses connections, a SQLite file locked past ``busy_timeout``, read-only, failing
with EIO, or on a full disk, the request is answered 503 ``database_unavailable``
with ``Retry-After`` (507 ``insufficient_storage`` for a full disk) instead of 500.
The connection that met the fault is dropped from the pool (:func:`_drop_faulty_connection`)
and PostgreSQL connections are pinged before use, so the first request after the
database is back is served on a fresh connection: no restart needed.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import ExceptionContext, make_url
from sqlalchemy.orm import Session, sessionmaker

from manager.errors import CoralError
from registry.errors import DatabaseUnavailableError, StorageFullError, format_bytes
from registry.settings import Settings

SQLITE_BUSY_TIMEOUT_MS = 60_000
WRITE_OPTION = "coral_write"

# SQLite's primary result codes (the low byte of an extended code), https://sqlite.org/rescode.html.
_SQLITE_BUSY, _SQLITE_LOCKED, _SQLITE_READONLY, _SQLITE_IOERR, _SQLITE_FULL, _SQLITE_CANTOPEN = 5, 6, 8, 10, 13, 14
# PostgreSQL SQLSTATEs that mean "the server cannot take this now", not "the request is wrong".
_PG_UNAVAILABLE_STATES = ("08", "57P", "53300", "25006", "55P03", "40001", "40P01")
_PG_DISK_FULL = "53100"
_SQLITE_PAGE_BYTES = 4096  # SQLite's default page size, which the registry keeps


def sqlite_path(url: str) -> Path | None:
    """The database file of a SQLite URL (None for in-memory or another dialect)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite" or not u.database or u.database == ":memory:":
        return None
    return Path(u.database)


def database_fault(exc: BaseException, *, sqlite_file: Path | None = None) -> CoralError | None:
    """The registry's answer to a database error that is the database's fault, or None for the rest.

    ``exc`` is SQLAlchemy's wrapper or the driver's own error (our ``BEGIN`` runs on the driver
    connection). Constraint violations and SQL errors stay None: they are bugs or conflicts the
    routes handle themselves, and retrying would not help.
    """
    orig: BaseException = exc.orig if isinstance(exc, sa_exc.DBAPIError) and exc.orig is not None else exc
    if isinstance(orig, sqlite3.Error):
        code = getattr(orig, "sqlite_errorcode", None)
        primary = code & 0xFF if isinstance(code, int) else None
        what = f"the SQLite database {sqlite_file}" if sqlite_file is not None else "the SQLite database"
        detail = f"{orig} ({getattr(orig, 'sqlite_errorname', 'SQLITE_ERROR')})"
        if primary == _SQLITE_FULL:
            from registry.store.base import free_bytes

            free = free_bytes(sqlite_file) if sqlite_file is not None else None
            has = f"{format_bytes(free)} free" if free is not None else "its free space unknown"
            # A write needs at least one more page in the WAL; how many more, SQLite does not say.
            return StorageFullError(
                f"{what} could not grow: its disk is full ({detail}); the request needs at least "
                f"{format_bytes(_SQLITE_PAGE_BYTES)} more for the database's log; the disk has {has} now.",
                needed_bytes=_SQLITE_PAGE_BYTES,
                free_bytes=free,
                where=str(sqlite_file or ""),
                field=None,
            )
        if primary in (_SQLITE_BUSY, _SQLITE_LOCKED):
            return DatabaseUnavailableError(
                f"{what} stayed locked by another process or connection for longer than the busy timeout "
                f"(CORAL_SQLITE_BUSY_TIMEOUT_SECONDS): {detail}.",
                field=None,
            )
        if primary == _SQLITE_READONLY:
            return DatabaseUnavailableError(f"{what} is read-only, so nothing can be written: {detail}.", field=None)
        if primary in (_SQLITE_IOERR, _SQLITE_CANTOPEN):
            return DatabaseUnavailableError(
                f"{what} could not be read or written (an I/O error): {detail}.", field=None
            )
        return None
    state = getattr(orig, "sqlstate", None) or ""
    if state == _PG_DISK_FULL:
        return StorageFullError(f"the PostgreSQL server's disk is full: {_first_line(orig)}.", field=None)
    if (
        state.startswith(_PG_UNAVAILABLE_STATES)
        or (isinstance(exc, sa_exc.DBAPIError) and exc.connection_invalidated)
        or (isinstance(exc, (sa_exc.OperationalError, sa_exc.InterfaceError)) and not state)
        or _is_psycopg_connection_error(orig)
    ):
        return DatabaseUnavailableError(f"the PostgreSQL server did not answer: {_first_line(orig)}.", field=None)
    return None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


def _is_psycopg_connection_error(exc: BaseException) -> bool:
    try:
        import psycopg
    except ImportError:  # pragma: no cover - psycopg is a registry dependency
        return False
    return isinstance(exc, (psycopg.OperationalError, psycopg.InterfaceError)) and not getattr(exc, "sqlstate", None)


def _drop_faulty_connection(context: ExceptionContext) -> None:
    """SQLAlchemy's ``handle_error``: a connection that met a fault of the file (I/O, read-only, full, locked)
    is closed instead of going back to the pool; the next request opens a fresh one."""
    orig = context.original_exception
    if isinstance(orig, sqlite3.Error) and database_fault(orig) is not None:
        context.is_disconnect = True
        context.invalidate_pool_on_disconnect = False  # only this connection: the others may be fine


def _on_sqlite_connect(dbapi_connection: sqlite3.Connection, _record: Any, busy_timeout_ms: int) -> None:
    dbapi_connection.isolation_level = None  # we emit BEGIN ourselves, see module docstring
    cur = dbapi_connection.cursor()
    try:
        # busy_timeout first: the journal_mode switch itself may wait for a lock.
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=FULL")
        cur.execute("PRAGMA foreign_keys=ON")
    finally:
        cur.close()


def _on_sqlite_begin(conn: Any) -> None:
    immediate = conn.get_execution_options().get(WRITE_OPTION, False)
    # On the DBAPI connection: through exec_driver_sql this was 8% of a lookup's CPU (py-spy, lookup_scale).
    conn.connection.driver_connection.execute("BEGIN IMMEDIATE" if immediate else "BEGIN")


def make_engine(
    url: str,
    *,
    pool_size: int = 10,
    max_overflow: int = 0,
    pool_timeout: float = 30.0,
    busy_timeout_ms: int = SQLITE_BUSY_TIMEOUT_MS,
) -> Engine:
    """An engine with the pragmas or pool settings this module's docstring explains."""
    backend = make_url(url).get_backend_name()
    if backend == "sqlite":
        path = sqlite_path(url)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"timeout": busy_timeout_ms / 1000, "check_same_thread": False},
            # Unbounded overflow: writers queueing on the write lock (busy_timeout) each hold a
            # connection; a bounded pool then starved readers into "QueuePool limit reached" 500s
            # under load (benchmarks/load.py, 200 clients). SQLite connections are only file handles.
            pool_size=pool_size,
            max_overflow=-1,  # connections over pool_size are closed on return: pool_size must cover the threads
        )
        event.listen(engine, "connect", lambda conn, record: _on_sqlite_connect(conn, record, busy_timeout_ms))
        event.listen(engine, "begin", _on_sqlite_begin)
        event.listen(engine, "handle_error", _drop_faulty_connection)
        return engine
    return create_engine(
        url,
        pool_size=pool_size,
        max_overflow=max_overflow,
        pool_timeout=pool_timeout,
        # A server that restarted closed every pooled connection: pinging at checkout swaps a dead one
        # for a new one, so requests after the restart succeed without restarting the registry.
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
            busy_timeout_ms=int(settings.sqlite_busy_timeout_seconds * 1000),
        )
        self.sqlite_file = sqlite_path(self.url) if sqlite else None
        self.read_sessions = sessionmaker(bind=self.engine, expire_on_commit=False, autoflush=False)
        self.write_sessions = sessionmaker(
            bind=self.engine.execution_options(**{WRITE_OPTION: True}), expire_on_commit=False, autoflush=False
        )

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    def fault(self, exc: BaseException) -> CoralError | None:
        """:func:`database_fault` with this database's file named in the message."""
        return database_fault(exc, sqlite_file=self.sqlite_file)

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
