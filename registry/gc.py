"""``coral gc``: delete blobs no catalog row points to, temp files of uploads that died, and stale upload intents.

Safe with many replicas and gc on any host, on the local and the S3 store,
because uploads and deletions agree through the database (the protocol and
its proof are in :mod:`registry.intents`):

* an upload records an intent before it streams and names its sha256 in it
  before the blob gets its address; the intent goes in the transaction that
  commits the row. gc never deletes a blob that a row or a live intent names;
* every deletion (:func:`delete_blob_if_unused`, also used by purge) re-checks
  rows and intents in one statement and deletes under the blob's lock, which
  the upload's row commit also takes after checking that its blob is there:
  a row can never be committed for a blob that is gone;
* intents past ``expires_at`` (their uploader crashed) are removed first and
  reported; the blobs they kept are then ordinary orphans;
* a temp file still being written is locked by its writer (``flock``) and S3
  multipart uploads whose sha256 has a live intent are kept; gc skips both;
* and, on top, anything modified within the grace period is kept
  (``CORAL_GC_GRACE_SECONDS``, default an hour).

The order of the bulk pass: list the store, then read the live intents, then
the rows (see :mod:`registry.intents` for why not rows first). The store's
``gc_guard`` is held throughout; it no longer orders uploads (they do not take
the store's lock any more) but keeps a ``coral backup`` on the same host whole.
"""

from __future__ import annotations

import time
from datetime import datetime, timezone

from registry import crud, intents
from registry.db import Database
from registry.store import BlobStore, GcReport


def delete_blob_if_unused(*, db: Database, store: BlobStore, sha256: str) -> bool:
    """Delete ``sha256``'s blob unless a row or a live upload intent names it; True if it was deleted.

    One write transaction holding the blob's lock, so it is ordered with every upload's
    bind (U3) and row commit (U5), on every host.
    """
    with db.write() as session:
        intents.lock_blob(session, sha256)
        if intents.blob_in_use(session, sha256):
            return False
        return store.delete(sha256)


def collect_garbage(*, db: Database, store: BlobStore, grace_seconds: float, dry_run: bool = False) -> GcReport:
    report = GcReport(dry_run=dry_run)
    now = time.time()
    cutoff = now - grace_seconds
    now_dt = datetime.fromtimestamp(now, timezone.utc)
    # Stale intents first: a crashed uploader's blob is collected in this same run.
    report.stale_intents = [s.describe() for s in intents.reap_stale(db, now=now_dt, dry_run=dry_run)]

    def pending() -> set[str]:
        with db.read() as session:
            return intents.live_sha256s(session, now=now_dt)

    with store.gc_guard():
        removed, in_flight = store.clean_temp(older_than=cutoff, dry_run=dry_run, in_use=pending)
        report.temp_files = removed
        report.kept_in_flight = in_flight
        blobs = list(store.iter_blobs())  # 1. list
        named = pending()  # 2. then the live intents
        with db.read() as session:  # 3. then the rows
            used = crud.referenced_blobs(session, candidates=[b.sha256 for b in blobs])
            report.live_intents = intents.count_live(session, now=now_dt)
        for blob in blobs:
            if blob.sha256 in used:
                continue
            if blob.sha256 in named:
                report.kept_intent += 1
                continue
            if blob.mtime >= cutoff:
                report.kept_young += 1
                continue
            if not dry_run and not delete_blob_if_unused(db=db, store=store, sha256=blob.sha256):
                if store.stat(blob.sha256) is not None:
                    report.kept_intent += 1  # an upload named it (or a row) after the bulk read
                continue
            report.orphan_blobs.append(blob.sha256)
            report.orphan_bytes += blob.size
    return report
