"""Upload intents: how an upload on any host keeps ``coral gc`` (and purge) on any host off its blob.

The problem
-----------
An upload stores its blob under ``<sha256>`` and only then commits the expert
row. In between, the blob has no row: a gc that lists it then, finds no row and
deletes it would leave the row (committed a moment later) pointing at nothing.
The store's file lock only orders processes on one host, and a grace period
only helps if every upload is faster than it. Here the database, which every
replica shares, orders them.

The protocol (``upload_intents``, migration 0004)
-------------------------------------------------
Upload U, on any host:

U1. before the first byte is streamed: INSERT an intent (random id, sha256
    NULL, host, pid, started_at, expires_at = now + ``CORAL_UPLOAD_INTENT_TTL_SECONDS``),
    committed on its own. The sha256 is not known yet; the temp file (local
    ``.incoming/*.part`` or the S3 store's local spool) is named by a random
    uuid and held by its writer's ``flock``, so gc leaves it alone anyway. The
    row makes the upload visible to gc on every host (reported as in flight).
U2. stream, hash, validate (nothing under the blob's address yet).
U3. in one write transaction holding :func:`lock_blob` (sha256): set the
    intent's sha256 and refresh ``expires_at``; commit. Only *after* this does
U4. the store put the blob under its address (local ``rename``; S3
    ``CompleteMultipartUpload``, or a refresh if the bytes are already there).
U5. in one write transaction holding :func:`lock_blob` (sha256): check the blob
    is there (``store.stat``), INSERT the expert row and DELETE the intent;
    commit. A failure anywhere after U1 deletes the intent (best effort; if the
    process dies, the intent expires).

Deleter D (``coral gc``, purge), for one sha256, in one write transaction
holding :func:`lock_blob`: if no live intent and no row names the sha256 (ONE
statement, so one snapshot) delete the blob; commit.

Why no row ever points to a deleted blob (safety, no clock involved): U5 and D
hold the same lock. If D ran first, the blob was gone before U5 looked, so U5
commits no row and the upload fails with a retryable 503. If U5 ran first, D's
statement (a fresh snapshot taken after it got the lock) sees the row.

Why the upload succeeds anyway (liveness): from U3 to U5 the intent names the
sha256, and D skips a sha256 with a live intent; a D that took the lock before
U3 deleted the old blob before U4 looked, so U4 stores it again. The intent row
is deleted in the row's own transaction, so every snapshot sees the intent or
the row, never neither. Only an intent past ``expires_at`` stops protecting
(U3 to U5 must take less than the TTL, default 6 hours; the upload would then
fail cleanly at U5, never leave a bad row).

gc's bulk pass (:func:`registry.gc.collect_garbage`) lists the store first, then
reads the live intents, then the rows. That order matters for its filter: with
PostgreSQL's READ COMMITTED each query has its own snapshot, and U5 turns
"intent" into "row" atomically, so intents-then-rows cannot miss both, while
rows-then-intents could (row read before U5, intents read after it). Anything
listed has had its intent since before the listing. The filter only saves work;
the locked per-blob check of D decides. The same ordering protects S3 multipart
uploads in flight: gc lists them first, then reads the intents, and keeps those
whose sha256 has one.

Locks: PostgreSQL ``pg_advisory_xact_lock`` on a key from the sha256 (released
at commit); SQLite write transactions are ``BEGIN IMMEDIATE`` and already
exclude each other. Clocks: ``expires_at`` is written by the uploader's clock and
compared with gc's; skew between hosts only needs to be small next to the TTL.
"""

from __future__ import annotations

import logging
import os
import socket
import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from sqlalchemy import ColumnElement, delete, exists, or_, select, text
from sqlalchemy.orm import Session

from registry.db import Database
from registry.models import Expert, UploadIntent

log = logging.getLogger("registry.intents")

#: Advisory-lock namespace (the first of pg_advisory_xact_lock's two int4 keys) for "a blob's sha256".
PG_BLOB_LOCK_SPACE = 0x0C0A1B10
HOST = socket.gethostname()[:255] or "unknown"


def _now() -> datetime:
    return datetime.now(timezone.utc)


def lock_blob(session: Session, sha256: str) -> None:
    """Serialize this write transaction with every other one that stores, commits or deletes ``sha256``."""
    if session.get_bind().dialect.name == "postgresql":
        key = int(sha256[:8], 16) - (1 << 31)  # a signed int4; a collision only makes two blobs wait for each other
        session.execute(text("SELECT pg_advisory_xact_lock(:space, :key)"), {"space": PG_BLOB_LOCK_SPACE, "key": key})
    # SQLite: registry.db begins write sessions with BEGIN IMMEDIATE, which already excludes every other writer.


def begin(db: Database, *, ttl_seconds: float, intent_id: str | None = None) -> str:
    """U1: record an upload about to stream; returns its id (``intent_id``, or a new one)."""
    intent_id = intent_id or uuid.uuid4().hex
    now = _now()
    with db.write() as session:
        session.add(
            UploadIntent(
                id=intent_id,
                sha256=None,
                host=HOST,
                pid=os.getpid(),
                started_at=now,
                expires_at=now + timedelta(seconds=ttl_seconds),
            )
        )
    return intent_id


def bind(db: Database, intent_id: str, sha256: str, *, ttl_seconds: float) -> None:
    """U3: name the sha256 the upload is about to store (committed before the store's put/rename)."""
    now = _now()
    expires = now + timedelta(seconds=ttl_seconds)
    with db.write() as session:
        lock_blob(session, sha256)
        intent = session.get(UploadIntent, intent_id)
        if intent is not None:
            intent.sha256, intent.expires_at = sha256, expires
        else:  # gc found it past its TTL while the body streamed: record it again
            session.add(
                UploadIntent(
                    id=intent_id, sha256=sha256, host=HOST, pid=os.getpid(), started_at=now, expires_at=expires
                )
            )


def finish(session: Session, intent_id: str) -> None:
    """U5: delete the intent inside the transaction that commits the expert row."""
    session.execute(delete(UploadIntent).where(UploadIntent.id == intent_id))


def drop(db: Database, intent_id: str) -> None:
    """Delete the intent of a failed upload; best effort (a leftover only keeps a blob until it expires)."""
    try:
        with db.write() as session:
            session.execute(delete(UploadIntent).where(UploadIntent.id == intent_id))
    except Exception as exc:
        log.warning("could not delete upload intent %s (it expires by itself): %s", intent_id, exc)


def _live(now: datetime) -> ColumnElement[bool]:
    return UploadIntent.expires_at > now


def live_sha256s(session: Session, *, now: datetime | None = None) -> set[str]:
    """The sha256s named by intents that have not expired."""
    now = now or _now()
    rows = session.scalars(select(UploadIntent.sha256).where(_live(now), UploadIntent.sha256.is_not(None)).distinct())
    return {s for s in rows if s}


def count_live(session: Session, *, now: datetime | None = None) -> int:
    now = now or _now()
    return len(session.scalars(select(UploadIntent.id).where(_live(now))).all())


def blob_in_use(session: Session, sha256: str, *, now: datetime | None = None) -> bool:
    """One statement (one snapshot): does a row or a live intent name ``sha256``?"""
    now = now or _now()
    named = exists().where(UploadIntent.sha256 == sha256, _live(now))
    used = exists().where(Expert.sha256 == sha256)
    return bool(session.scalar(select(or_(named, used))))


@dataclass(frozen=True)
class StaleIntent:
    id: str
    sha256: str | None
    host: str
    pid: int
    started_at: datetime
    expires_at: datetime

    def describe(self) -> str:
        what = self.sha256 or "(still streaming, no sha256 yet)"
        return (
            f"{self.id} for {what} by {self.host} pid {self.pid}, started {self.started_at:%Y-%m-%dT%H:%M:%SZ}, "
            f"expired {self.expires_at:%Y-%m-%dT%H:%M:%SZ}"
        )


def reap_stale(db: Database, *, now: datetime | None = None, dry_run: bool = False) -> list[StaleIntent]:
    """Delete (or, dry run, list) intents past ``expires_at``: their uploaders died or gave up."""
    now = now or _now()
    with db.write() as session:
        rows = session.scalars(
            select(UploadIntent).where(UploadIntent.expires_at <= now).order_by(UploadIntent.started_at)
        ).all()
        stale = [StaleIntent(r.id, r.sha256, r.host, r.pid, r.started_at, r.expires_at) for r in rows]
        if stale and not dry_run:
            session.execute(delete(UploadIntent).where(UploadIntent.expires_at <= now))
    return stale
