"""``ChannelStore``: ``<cache>/channels.sqlite``, the channel states and expert signatures kept for offline use."""

from __future__ import annotations

import contextlib
import json
import sqlite3
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

_SCHEMA = """
CREATE TABLE IF NOT EXISTS channel_states (
    registry      TEXT NOT NULL,
    backbone_hash TEXT NOT NULL,
    channel       TEXT NOT NULL,
    etag          TEXT,
    state         TEXT NOT NULL,
    synced_at     REAL NOT NULL,
    PRIMARY KEY (registry, backbone_hash, channel)
);
CREATE TABLE IF NOT EXISTS signatures (
    signature     TEXT PRIMARY KEY,
    sha256        TEXT NOT NULL,
    record        TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS signatures_sha ON signatures (sha256);
"""


class ChannelStore:
    """``<cache root>/channels.sqlite``: channel states and expert signatures, for offline use (WAL, busy timeout)."""

    def __init__(self, root: str | Path) -> None:
        self.path = Path(root).expanduser() / "channels.sqlite"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, timeout=60.0, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA busy_timeout = 60000")
        with contextlib.suppress(sqlite3.OperationalError):
            self._db.execute("PRAGMA journal_mode = WAL")
        with self._lock:
            self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> ChannelStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def save_state(self, state: Mapping[str, Any], *, etag: str | None, registry: str) -> None:
        with self._lock:
            self._db.execute(
                "INSERT INTO channel_states (registry, backbone_hash, channel, etag, state, synced_at) "
                "VALUES (?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (registry, backbone_hash, channel) DO UPDATE SET etag=excluded.etag, "
                "state=excluded.state, synced_at=excluded.synced_at",
                (registry, state["backbone_hash"], state["channel"], etag, json.dumps(dict(state)), time.time()),
            )

    def load_state(
        self, backbone_hash: str, channel: str, *, registry: str | None = None
    ) -> tuple[dict[str, Any], str | None, float] | None:
        """``(state, etag, synced_at)`` last saved (from ``registry``, else from any), or None."""
        sql = "SELECT state, etag, synced_at FROM channel_states WHERE backbone_hash = ? AND channel = ?"
        params: list[Any] = [backbone_hash, channel]
        if registry is not None:
            sql += " AND registry = ?"
            params.append(registry)
        with self._lock:
            row = self._db.execute(sql + " ORDER BY synced_at DESC LIMIT 1", params).fetchone()
        if row is None:
            return None
        return json.loads(row[0]), row[1], float(row[2])

    def save_signatures(self, sha256: str, signatures: Sequence[Mapping[str, Any]]) -> None:
        with self._lock:
            self._db.executemany(
                "INSERT OR IGNORE INTO signatures (signature, sha256, record) VALUES (?, ?, ?)",
                [(str(s["signature"]), sha256, json.dumps(dict(s))) for s in signatures],
            )

    def signatures(self, sha256: str) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT record FROM signatures WHERE sha256 = ? ORDER BY rowid", (sha256,)
            ).fetchall()
        return [json.loads(r[0]) for r in rows]


__all__ = ["ChannelStore"]
