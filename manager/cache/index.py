"""The cache's metadata index: one SQLite file (WAL) shared by every process using the cache.

Concurrent processes: SQLite in WAL mode with a busy timeout, so writers queue instead of
failing and a crashed process leaves no torn index. Every write is one transaction taken up
front (``BEGIN IMMEDIATE``); within a process an ``RLock`` serializes the one connection.
A write refused by a full disk becomes :class:`~manager.errors.InsufficientDiskSpaceError`,
any other refusal :class:`~manager.errors.CacheError`; either way nothing was changed.

Rows that belong to a process (reservations of downloads in flight, blobs marked active)
count only while that process lives (:func:`pid_alive`).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from manager.cache.layout import CacheLayout
from manager.constants import format_size
from manager.errors import CacheError, InsufficientDiskSpaceError

_SQLITE_FULL = 13  # SQLite's primary result code for "database or disk is full"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS blobs (
    sha256      TEXT PRIMARY KEY,
    size        INTEGER NOT NULL,
    added_at    REAL NOT NULL,
    last_used   REAL NOT NULL,
    use_count   INTEGER NOT NULL DEFAULT 0,
    pinned      INTEGER NOT NULL DEFAULT 0,
    verified_at REAL,
    mtime_ns    INTEGER
);
CREATE INDEX IF NOT EXISTS blobs_lru ON blobs (pinned, last_used);
CREATE TABLE IF NOT EXISTS experts (
    registry    TEXT NOT NULL,
    id          INTEGER NOT NULL,
    sha256      TEXT NOT NULL,
    backbone_hash TEXT,
    normalized_instruction TEXT,
    record      TEXT NOT NULL,
    updated_at  REAL NOT NULL,
    PRIMARY KEY (registry, id)
);
CREATE INDEX IF NOT EXISTS experts_sha ON experts (sha256);
CREATE INDEX IF NOT EXISTS experts_task ON experts (backbone_hash, normalized_instruction);
CREATE TABLE IF NOT EXISTS catalogs (
    registry    TEXT NOT NULL,
    backbone_hash TEXT NOT NULL,
    fetched_at  REAL NOT NULL,
    etag        TEXT,
    experts     TEXT NOT NULL,
    PRIMARY KEY (registry, backbone_hash)
);
CREATE TABLE IF NOT EXISTS reservations (
    sha256      TEXT NOT NULL,
    pid         INTEGER NOT NULL,
    size        INTEGER NOT NULL,
    created_at  REAL NOT NULL,
    PRIMARY KEY (sha256, pid)
);
CREATE TABLE IF NOT EXISTS active (
    sha256      TEXT NOT NULL,
    pid         INTEGER NOT NULL,
    since       REAL NOT NULL,
    PRIMARY KEY (sha256, pid)
);
"""


def pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def free_bytes(path: Path) -> int:
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return 0


class CacheIndex(CacheLayout):
    """A cache folder opened: its layout plus its index, the connection every part of the cache goes through.

    ``budget`` and ``verify_on_use`` are the opener's settings (:class:`manager.cache.ExpertCache` sets them).
    """

    budget: int
    verify_on_use: str

    def __init__(self, root: str | os.PathLike[str]) -> None:
        super().__init__(root)
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.index_path, timeout=60.0, isolation_level=None, check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA busy_timeout = 60000")
        with contextlib.suppress(sqlite3.OperationalError):
            self._db.execute("PRAGMA journal_mode = WAL")
        self._db.execute("PRAGMA synchronous = NORMAL")
        self._depth = 0
        with self._tx():
            for stmt in _SCHEMA.strip().split(";"):
                if stmt.strip():
                    self._db.execute(stmt)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """One write transaction, taken up front (BEGIN IMMEDIATE) so concurrent writers queue.

        Re-entrant: a nested use joins the outer transaction.
        """
        with self._lock:
            if self._depth:
                self._depth += 1
                try:
                    yield self._db
                finally:
                    self._depth -= 1
                return
            try:
                self._db.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                raise self._index_error(exc) from exc
            self._depth = 1
            try:
                yield self._db
            except BaseException as exc:
                # SQLite may have rolled back by itself already (a full disk, an I/O error).
                with contextlib.suppress(sqlite3.Error):
                    self._db.execute("ROLLBACK")
                if isinstance(exc, sqlite3.OperationalError):
                    raise self._index_error(exc) from exc
                raise
            else:
                try:
                    self._db.execute("COMMIT")
                except sqlite3.OperationalError as exc:
                    with contextlib.suppress(sqlite3.Error):
                        self._db.execute("ROLLBACK")
                    raise self._index_error(exc) from exc
            finally:
                self._depth = 0

    def _index_error(self, exc: sqlite3.Error) -> CacheError:
        code = getattr(exc, "sqlite_errorcode", None)
        if isinstance(code, int) and code & 0xFF == _SQLITE_FULL:
            free = free_bytes(self.root)
            return InsufficientDiskSpaceError(
                f"the cache index {self.index_path} could not be written: the disk is full ({exc}; "
                f"{format_size(free)} free); nothing was changed",
                field="CORAL_CACHE_DIR",
            )
        return CacheError(
            f"the cache index {self.index_path} could not be written ({exc}); nothing was changed",
            field="CORAL_CACHE_DIR",
            fix="Another process may hold it locked, or the disk is failing; retry, then `coral-pull verify`.",
        )

    def _rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return list(self._db.execute(sql, params))

    def _blob_row(self, sha256: str) -> sqlite3.Row | None:
        rows = self._rows("SELECT * FROM blobs WHERE sha256 = ?", (sha256,))
        return rows[0] if rows else None

    def _forget_blob(self, sha: str) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM blobs WHERE sha256 = ?", (sha,))

    def _active_shas(self) -> set[str]:
        """Blobs a live process has marked active; the rows of dead processes are dropped on the way."""
        live: set[str] = set()
        dead: list[tuple[str, int]] = []
        for row in self._rows("SELECT sha256, pid FROM active"):
            if pid_alive(int(row["pid"])):
                live.add(row["sha256"])
            else:
                dead.append((row["sha256"], int(row["pid"])))
        if dead:
            with self._tx() as db:
                db.executemany("DELETE FROM active WHERE sha256 = ? AND pid = ?", dead)
        return live


__all__ = ["CacheIndex", "free_bytes", "pid_alive"]
