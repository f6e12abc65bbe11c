"""``coral gc``: delete blobs no catalog row points to, and temp files of uploads that died.

Never deletes what an upload in flight needs:

* a temp file still being written is locked by its writer (``flock``); gc skips locked ones;
* a blob whose row is about to be committed: uploads hold the store's commit
  guard (shared) from storing the blob until the row is committed; gc takes it
  exclusively, so it sees either no blob or blob and row;
* and, on top, anything modified within the grace period is kept
  (``CORAL_GC_GRACE_SECONDS``, default an hour).
"""

from __future__ import annotations

import time

from registry import crud
from registry.db import Database
from registry.store import BlobStore, GcReport


def collect_garbage(*, db: Database, store: BlobStore, grace_seconds: float, dry_run: bool = False) -> GcReport:
    report = GcReport(dry_run=dry_run)
    cutoff = time.time() - grace_seconds
    removed, in_flight = store.clean_temp(older_than=cutoff, dry_run=dry_run)
    report.temp_files = removed
    report.kept_in_flight = in_flight
    with store.gc_guard():
        blobs = list(store.iter_blobs())
        with db.read() as session:
            used = crud.referenced_blobs(session, candidates=[b.sha256 for b in blobs])
        for blob in blobs:
            if blob.sha256 in used:
                continue
            if blob.mtime >= cutoff:
                report.kept_young += 1
                continue
            if dry_run or store.delete(blob.sha256):
                report.orphan_blobs.append(blob.sha256)
                report.orphan_bytes += blob.size
    return report
