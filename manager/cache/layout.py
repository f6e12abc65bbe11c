"""Where the cache keeps things on disk, and the names it gives them.

Layout (``$CORAL_CACHE_DIR``, default ``~/.cache/coral``; huggingface_hub style, blobs by hash)::

    ~/.cache/coral/
    ├── index.sqlite          metadata index (WAL): blobs, experts, catalog snapshots, pins, actives
    ├── blobs/
    │   ├── 3f/
    │   │   └── 3f9a…e1       one expert file, named by its sha256, read-only (0444)
    │   └── c0/
    │       └── c04b…7d
    ├── partial/
    │   └── 3f9a…e1.partial   an interrupted download; resumed (HTTP Range) by the next pull
    ├── locks/
    │   └── 3f9a…e1.lock      flock per blob: one downloader at a time, the others wait and reuse
    └── embeddings/
        └── <model key>.npz   the router's catalog embeddings (manager.router.EmbeddingStore)

A blob's name is the sha256 of its bytes, lower-case hex, checked (:func:`check_sha`) before
it becomes a path, so no argument can name a file outside these folders.
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator
from pathlib import Path

from filelock import FileLock

from manager.errors import IntegrityError

SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


def check_sha(sha256: str) -> str:
    """``sha256`` normalized (stripped, lower-case), or IntegrityError if it is not 64 hex digits."""
    sha = sha256.strip().lower()
    if not SHA256_RE.match(sha):
        raise IntegrityError(
            f"{sha256!r} is not a sha256 (64 hex digits)",
            field="sha256",
            fix="Pass the expert's sha256 as the registry lists it.",
        )
    return sha


class CacheLayout:
    """The folders of a cache at ``root`` (created if missing) and the path of each blob, partial and lock."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.blobs_dir = self.root / "blobs"
        self.partial_dir = self.root / "partial"
        self.locks_dir = self.root / "locks"
        for d in (self.root, self.blobs_dir, self.partial_dir, self.locks_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.index_path = self.root / "index.sqlite"

    def blob_path(self, sha256: str) -> Path:
        sha = check_sha(sha256)
        return self.blobs_dir / sha[:2] / sha

    def partial_path(self, sha256: str) -> Path:
        return self.partial_dir / f"{check_sha(sha256)}.partial"

    @contextlib.contextmanager
    def blob_lock(self, sha256: str) -> Iterator[None]:
        """Exclusive per-blob lock across processes (an flock: released by the kernel if we die)."""
        with FileLock(self.locks_dir / f"{check_sha(sha256)}.lock", mode=0o644):
            yield


__all__ = ["SHA256_RE", "CacheLayout", "check_sha"]
