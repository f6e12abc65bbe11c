"""The blobs on disk as the index knows them: integrity on use, the LRU clock, pins and actives.

Integrity: every use checks the blob's size (one ``stat``). The full sha256 is checked when
the blob is written (while downloading), by ``coral-pull verify``, and on use whenever the
file's mtime differs from the one recorded at verification (it was written to since: in
doubt, hash). Hashing 26 MB costs ~30-60 ms on a robot CPU, too much for every switch inside
a control loop, and the size+mtime check catches truncation and in-place writes for the price
of a ``stat``; silent bit rot is what the periodic ``verify`` is for (``verify_on_use="always"``
hashes on every use). A blob that fails is deleted and fetched again by the next pull.

Pinned blobs, and blobs a live process has marked active (the merged expert), are never evicted.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

from manager.cache.index import CacheIndex
from manager.cache.layout import check_sha
from manager.fs import sha256_file


class BlobStore(CacheIndex):
    """Rows of the ``blobs`` and ``active`` tables, kept in step with the files under ``blobs/``."""

    #: The last blob dropped for failing its check, and why (``(sha256, reason)``).
    last_dropped: tuple[str, str] | None = None

    def path_for(self, sha256: str, *, touch: bool = True, verify: bool | None = None) -> Path | None:
        """The blob's path if it is cached and intact, else None (a bad blob is dropped).

        ``verify=None`` follows ``verify_on_use``; ``True`` forces a full sha256.
        """
        sha = check_sha(sha256)
        row = self._blob_row(sha)
        path = self.blob_path(sha)
        if row is None:
            return None
        try:
            st = path.stat()
        except FileNotFoundError:
            self._forget_blob(sha)
            return None
        if st.st_size != int(row["size"]):
            self._drop_blob(sha, f"size {st.st_size} != {row['size']}")
            return None
        must_hash = verify is True or (
            verify is None
            and (
                self.verify_on_use == "always"
                or (self.verify_on_use == "auto" and (row["verified_at"] is None or row["mtime_ns"] != st.st_mtime_ns))
            )
        )
        if must_hash:
            if sha256_file(path) != sha:
                self._drop_blob(sha, "sha256 mismatch")
                return None
            with self._tx() as db:
                db.execute(
                    "UPDATE blobs SET verified_at = ?, mtime_ns = ? WHERE sha256 = ?",
                    (time.time(), st.st_mtime_ns, sha),
                )
        if touch:
            self.touch(sha)
        return path

    def touch(self, sha256: str) -> None:
        """Mark a blob used now (the LRU clock)."""
        with self._tx() as db:
            db.execute(
                "UPDATE blobs SET last_used = ?, use_count = use_count + 1 WHERE sha256 = ?", (time.time(), sha256)
            )

    def has(self, sha256: str) -> bool:
        return self.path_for(sha256, touch=False, verify=False) is not None

    def _drop_blob(self, sha: str, why: str) -> None:
        """A blob that failed its check: delete file and row (the next pull fetches it again)."""
        path = self.blob_path(sha)
        with contextlib.suppress(FileNotFoundError):
            path.chmod(0o644)
            path.unlink()
        self._forget_blob(sha)
        self.last_dropped = (sha, why)

    def _commit_blob(self, sha: str, size: int) -> None:
        """The row of a blob just renamed into place (verified); its reservation is spent."""
        st = self.blob_path(sha).stat()
        now = time.time()
        with self._tx() as db:
            db.execute(
                "INSERT INTO blobs (sha256, size, added_at, last_used, use_count, pinned, verified_at, mtime_ns) "
                "VALUES (?, ?, ?, ?, 1, 0, ?, ?) ON CONFLICT (sha256) DO UPDATE SET size=excluded.size, "
                "last_used=excluded.last_used, verified_at=excluded.verified_at, mtime_ns=excluded.mtime_ns",
                (sha, size, now, now, now, st.st_mtime_ns),
            )
            db.execute("DELETE FROM reservations WHERE sha256 = ? AND pid = ?", (sha, os.getpid()))

    # ------------------------------------------------------------------ pins / actives
    def pin(self, sha256: str) -> None:
        with self._tx() as db:
            db.execute("UPDATE blobs SET pinned = 1 WHERE sha256 = ?", (check_sha(sha256),))

    def unpin(self, sha256: str) -> None:
        with self._tx() as db:
            db.execute("UPDATE blobs SET pinned = 0 WHERE sha256 = ?", (check_sha(sha256),))

    def mark_active(self, sha256: str, *, exclusive: bool = True) -> None:
        """This process is using the blob (merged into its model): never evict it while we live.

        ``exclusive`` releases this process's other actives first (one merged expert at a time).
        """
        with self._tx() as db:
            if exclusive:
                db.execute("DELETE FROM active WHERE pid = ?", (os.getpid(),))
            db.execute(
                "INSERT OR REPLACE INTO active (sha256, pid, since) VALUES (?, ?, ?)",
                (check_sha(sha256), os.getpid(), time.time()),
            )

    def release(self, sha256: str | None = None) -> None:
        with self._tx() as db:
            if sha256 is None:
                db.execute("DELETE FROM active WHERE pid = ?", (os.getpid(),))
            else:
                db.execute("DELETE FROM active WHERE sha256 = ? AND pid = ?", (sha256, os.getpid()))


__all__ = ["BlobStore"]
