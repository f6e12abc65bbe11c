"""The blob store protocol every backend implements (a local folder, S3).

The upload flow is one way: :meth:`BlobStore.new_upload` gives a
:class:`BlobWriter` (a temp file on local disk, hashed while written, so the
format validator can read it) -> the caller validates it -> it calls
:meth:`BlobStore.commit` (the bytes become durable under their sha256) and then
commits the catalog row. What keeps ``coral gc`` on any host from deleting a blob
whose row is about to be committed is in the database, not in the store
(:mod:`registry.intents`). The store's guards order only processes on one
host: a backup (:meth:`BlobStore.commit_guard`, shared) against gc, purge and
fsck repair (:meth:`BlobStore.gc_guard`, exclusive).
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from collections.abc import Callable, Collection, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from registry.errors import StorageFullError, StorageUnavailableError, format_bytes

#: errnos that mean "no room": the disk (or the user's quota, or the filesystem's file size limit) is full.
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})

_SHA256_RE = re.compile(r"^[0-9a-f]{64}$")


def is_sha256(value: str) -> bool:
    return bool(_SHA256_RE.match(value))


def free_bytes(path: str | os.PathLike[str]) -> int | None:
    """Bytes free on the filesystem holding ``path`` (its nearest existing parent), None if unknown."""
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def storage_fault(
    exc: OSError, *, action: str, where: str | os.PathLike[str], needed_bytes: int | None = None
) -> StorageFullError | StorageUnavailableError:
    """The registry's answer to an OSError of the store: 507 for a full disk, 503 (retry) for the rest.

    ``action`` says what was being done (``"storing the upload"``), ``where`` the folder it was done in;
    ``needed_bytes`` is how much the request needed there, where known.
    """
    reason = f"{exc.strerror or exc} ({errno.errorcode.get(exc.errno or 0, 'errno ' + str(exc.errno))})"
    if exc.errno in FULL_ERRNOS:
        free = free_bytes(where)
        need = f"needs {format_bytes(needed_bytes)}" if needed_bytes is not None else "needs more room"
        has = f"{format_bytes(free)} free" if free is not None else "its free space unknown"
        return StorageFullError(
            f"{action} failed: the disk holding {where} is full ({reason}); "
            f"the request {need}, the disk has {has} now.",
            needed_bytes=needed_bytes,
            free_bytes=free,
            where=str(where),
            field="file",
        )
    return StorageUnavailableError(f"{action} failed on {where}: {reason}.", field="file")


@dataclass(frozen=True)
class BlobInfo:
    sha256: str
    size: int
    #: Last modification (unix seconds); gc keeps blobs younger than its grace period.
    mtime: float


@dataclass
class GcReport:
    """What ``coral gc`` removed (or, with ``--dry-run``, would remove)."""

    orphan_blobs: list[str] = field(default_factory=list)
    orphan_bytes: int = 0
    temp_files: list[str] = field(default_factory=list)
    kept_young: int = 0
    #: Temp files still locked by their writer, and S3 multipart uploads that are young or have a live intent.
    kept_in_flight: int = 0
    #: Blobs without a row kept because a live upload intent names them (an upload between store and row).
    kept_intent: int = 0
    #: Upload intents not yet expired (uploads in flight on any host).
    live_intents: int = 0
    #: Intents past their expiry that gc removed (or would remove), described for the operator.
    stale_intents: list[str] = field(default_factory=list)
    dry_run: bool = False


@runtime_checkable
class BlobWriter(Protocol):
    """An upload in flight: bytes go to a local temp file and into a running sha256."""

    @property
    def path(self) -> Path:
        """The temp file (local), readable by the validator once :meth:`finish` returned."""
        ...

    @property
    def size(self) -> int: ...

    @property
    def sha256(self) -> str | None:
        """The hash, once :meth:`finish` returned."""
        ...

    def write(self, data: bytes) -> None: ...

    def finish(self) -> str:
        """Flush and fsync; returns the sha256 of everything written."""
        ...

    def abort(self) -> None:
        """Remove the temp file; safe to call twice and after :meth:`BlobStore.commit`."""
        ...


@runtime_checkable
class BlobStore(Protocol):
    """Content-addressed, immutable blobs named by their sha256."""

    def describe(self) -> str: ...

    def new_upload(self) -> BlobWriter: ...

    def commit(self, writer: BlobWriter) -> bool:
        """Make the finished upload durable under its sha256; True if it was not stored before."""
        ...

    def stat(self, sha256: str) -> BlobInfo | None: ...

    def read(
        self, sha256: str, start: int = 0, end: int | None = None, *, chunk_size: int = 1 << 20
    ) -> Iterator[bytes]:
        """Bytes ``[start, end)`` of a blob, in chunks, without holding it in memory."""
        ...

    def delete(self, sha256: str) -> bool: ...

    def iter_blobs(self) -> Iterator[BlobInfo]: ...

    def clean_temp(
        self, *, older_than: float, dry_run: bool = False, in_use: Callable[[], Collection[str]] | None = None
    ) -> tuple[list[str], int]:
        """Remove temp files last written before ``older_than`` (unix s) whose writer is gone.

        ``in_use`` gives the sha256s that live upload intents name; a store whose temp objects are
        named by their sha256 (S3 multipart uploads) calls it *after* listing them and keeps those.
        Returns (removed names, number kept because an upload is still writing them).
        """
        ...

    def commit_guard(self) -> AbstractContextManager[None]:
        """Held (shared) by ``coral backup`` so that gc and purge on this host delete nothing under it."""
        ...

    def gc_guard(self) -> AbstractContextManager[None]:
        """Held (exclusive) by gc, purge and ``fsck --repair`` while they delete or move blobs."""
        ...
