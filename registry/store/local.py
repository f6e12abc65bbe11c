"""Blobs in a local folder: ``<root>/ab/cd/<sha256>``, uploads in ``<root>/.incoming/``.

Durability: an upload is written to a temp file in ``.incoming`` (the same
filesystem as the blobs, so the final rename is atomic), fsynced, renamed to
its content address, and the directory entry is fsynced too. Only then does the
caller commit the catalog row.

Uploads in flight hold an exclusive ``flock`` on their temp file, so ``coral
gc`` can tell a live upload (locked) from the leftover of a crashed one (the
kernel drops the lock with the process). ``<root>/.lock`` orders a backup
(shared) against gc, purge and fsck repair (exclusive) on this host; uploads
and gc are ordered through the database (:mod:`registry.intents`).

Faults: every OSError of a write becomes :class:`~registry.errors.StorageFullError`
(507: the disk is full, with the bytes needed and free) or
:class:`~registry.errors.StorageUnavailableError` (503, retry: EIO, a read-only
filesystem). A writer that fails mid-upload deletes its temp file at once (the
space goes back to the disk) and then takes the rest of the body without
writing it, raising at :meth:`LocalBlobWriter.finish`: the server has read the
whole request when it answers, so the client reads the answer instead of a
connection reset, and the answer can say how many bytes the upload needed.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import os
import uuid
from collections.abc import Callable, Collection, Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import IO

from manager.fs import fsync_dir
from registry.store.base import BlobInfo, BlobWriter, is_sha256, storage_fault

INCOMING = ".incoming"
TEMP_SUFFIX = ".part"


def _makedirs_durable(path: Path, stop: Path) -> None:
    """mkdir -p, fsyncing each parent whose entry we created (a new blob's folder must survive too)."""
    missing: list[Path] = []
    p = path
    while not p.exists() and p != stop:
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            continue
        fsync_dir(d.parent)


class LocalBlobWriter:
    """One upload's temp file, locked while it is written (see module docstring)."""

    def __init__(self, incoming: Path) -> None:
        name = f"upload-{os.getpid()}-{uuid.uuid4().hex}{TEMP_SUFFIX}"
        self._path = incoming / name
        try:
            fd = os.open(self._path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as exc:
            raise storage_fault(exc, action="starting the upload", where=incoming.parent) from exc
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._fh: IO[bytes] | None = os.fdopen(fd, "wb", buffering=1 << 20)
        self._hash = hashlib.sha256()
        self._size = 0
        self._sha256: str | None = None
        self._fault: OSError | None = None

    @property
    def path(self) -> Path:
        return self._path

    @property
    def size(self) -> int:
        return self._size

    @property
    def sha256(self) -> str | None:
        return self._sha256

    def write(self, data: bytes) -> None:
        self._size += len(data)
        if self._fault is not None:
            return  # failed already: take the rest of the body without writing it (module docstring)
        assert self._fh is not None, "write after finish/abort"
        try:
            self._fh.write(data)
        except OSError as exc:
            self._fail(exc)
            return
        self._hash.update(data)

    def _fail(self, exc: OSError) -> None:
        """Give the disk its space back now; the error is raised by :meth:`finish`."""
        self._fault = exc
        self._discard()

    def _discard(self) -> None:
        try:
            os.unlink(self._path)
        except FileNotFoundError:
            pass
        if self._fh is not None:
            fh, self._fh = self._fh, None
            # Its buffer cannot be written either: drop it with the descriptor.
            with contextlib.suppress(OSError):
                fh.close()

    def finish(self) -> str:
        if self._fault is None:
            assert self._fh is not None
            try:
                self._fh.flush()
                os.fsync(self._fh.fileno())
            except OSError as exc:
                self._fail(exc)
        if self._fault is not None:
            # Only now is it known how much the upload needed: all of it, as the temp file is gone.
            raise storage_fault(
                self._fault, action="storing the upload", where=self._path.parent.parent, needed_bytes=self._size
            ) from self._fault
        self._sha256 = self._hash.hexdigest()
        return self._sha256

    def close(self) -> None:
        """Close the file (and drop the lock) without touching the path."""
        if self._fh is not None:
            fh, self._fh = self._fh, None
            fh.close()

    def abort(self) -> None:
        self._discard()


class LocalBlobStore:
    """The embedded default store (see module docstring)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).expanduser().absolute()
        self.incoming = self.root / INCOMING
        self.incoming.mkdir(parents=True, exist_ok=True)
        self._lock_path = self.root / ".lock"

    def describe(self) -> str:
        return f"local folder {self.root}"

    def path_for(self, sha256: str) -> Path:
        if not is_sha256(sha256):
            # Never let anything but 64 hex digits near a filesystem path.
            raise ValueError(f"not a sha256: {sha256[:80]!r}")
        return self.root / sha256[:2] / sha256[2:4] / sha256

    # ------------------------------------------------------------------ writing
    def new_upload(self) -> LocalBlobWriter:
        return LocalBlobWriter(self.incoming)

    def commit(self, writer: BlobWriter) -> bool:
        assert isinstance(writer, LocalBlobWriter)
        sha = writer.sha256
        if sha is None:
            raise RuntimeError("commit() before finish()")
        dest = self.path_for(sha)
        try:
            if dest.exists():
                # Same bytes already stored once; refresh the mtime so gc's grace period restarts.
                os.utime(dest)
                writer.abort()
                return False
            _makedirs_durable(dest.parent, self.root)
            os.chmod(writer.path, 0o444)  # content-addressed blobs never change
            os.replace(writer.path, dest)
            fsync_dir(dest.parent)
            return True
        except OSError as exc:
            # The caller cannot tell whether the rename happened: it undoes the upload through the
            # database (registry.uploads), which deletes the blob only if nothing names it.
            writer.abort()
            raise storage_fault(exc, action="storing the blob", where=self.root, needed_bytes=writer.size) from exc
        finally:
            writer.close()

    # ------------------------------------------------------------------ reading
    def stat(self, sha256: str) -> BlobInfo | None:
        try:
            st = self.path_for(sha256).stat()
        except (FileNotFoundError, ValueError):
            return None
        return BlobInfo(sha256=sha256, size=st.st_size, mtime=st.st_mtime)

    def read(
        self, sha256: str, start: int = 0, end: int | None = None, *, chunk_size: int = 1 << 20
    ) -> Iterator[bytes]:
        try:
            fh = open(self.path_for(sha256), "rb", buffering=0)  # noqa: SIM115 - closed by the generator
        except FileNotFoundError:
            raise
        except OSError as exc:
            raise storage_fault(exc, action=f"reading blob {sha256}", where=self.root) from exc
        return self._chunks(fh, sha256, start, end, chunk_size)

    @staticmethod
    def _chunks(fh: IO[bytes], sha256: str, start: int, end: int | None, chunk_size: int) -> Iterator[bytes]:
        with fh:
            if end is None:
                end = os.fstat(fh.fileno()).st_size
            fh.seek(start)
            remaining = end - start
            while remaining > 0:
                chunk = fh.read(min(chunk_size, remaining))
                if not chunk:
                    raise OSError(errno.EIO, f"blob {sha256} is shorter than expected")
                remaining -= len(chunk)
                yield chunk

    def local_path(self, sha256: str) -> Path:
        return self.path_for(sha256)

    # ------------------------------------------------------------------ maintenance
    def delete(self, sha256: str) -> bool:
        path = self.path_for(sha256)
        try:
            path.unlink()
        except FileNotFoundError:
            return False
        fsync_dir(path.parent)
        return True

    def iter_blobs(self) -> Iterator[BlobInfo]:
        for a in sorted(self.root.iterdir()):
            if len(a.name) != 2 or not a.is_dir():
                continue
            for b in sorted(a.iterdir()):
                if len(b.name) != 2 or not b.is_dir():
                    continue
                for f in sorted(b.iterdir()):
                    if is_sha256(f.name) and f.name.startswith(a.name + b.name):
                        try:
                            st = f.stat()
                        except FileNotFoundError:
                            continue
                        yield BlobInfo(sha256=f.name, size=st.st_size, mtime=st.st_mtime)

    def clean_temp(
        self, *, older_than: float, dry_run: bool = False, in_use: Callable[[], Collection[str]] | None = None
    ) -> tuple[list[str], int]:
        # Temp files are named by a uuid and held by their writer's flock; ``in_use`` is not needed here.
        removed: list[str] = []
        in_flight = 0
        for f in sorted(self.incoming.glob(f"*{TEMP_SUFFIX}")):
            try:
                if f.stat().st_mtime >= older_than:
                    continue
                fd = os.open(f, os.O_RDONLY)
            except FileNotFoundError:
                continue
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    in_flight += 1  # a live upload holds it
                    continue
                if not dry_run:
                    try:
                        f.unlink()
                    except FileNotFoundError:
                        continue
                removed.append(f.name)
            finally:
                os.close(fd)
        return removed, in_flight

    @contextmanager
    def _flock(self, mode: int) -> Iterator[None]:
        fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, mode)
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def commit_guard(self) -> AbstractContextManager[None]:
        return self._flock(fcntl.LOCK_SH)

    def gc_guard(self) -> AbstractContextManager[None]:
        return self._flock(fcntl.LOCK_EX)
