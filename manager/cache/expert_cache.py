"""``ExpertCache``: the cache opened with the robot's settings, and the two ways bytes enter it.

:meth:`ExpertCache.fetch` downloads an expert (once, whoever else pulls it at the same time),
:meth:`ExpertCache.add_file` adopts a local file. Either way a blob appears under ``blobs/``
only by ``rename`` of a fully written, fsynced, sha256-verified file, after room was made
for it under the budget.

A disk that fills up: a download cut by a full disk keeps its partial file (a prefix of the
right bytes, under ``partial/``, never served) for the next pull to resume, releases its budget
reservation and adds no index row; an index write that fails for the same reason moves a
verified blob back to ``partial/`` rather than leaving a file the index does not know. Either
way the error is :class:`~manager.errors.InsufficientDiskSpaceError` (``coral-pull`` exit 5),
and the index and the files agree (``coral-pull verify`` is clean).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from manager import constants
from manager.cache.budget import Budget
from manager.cache.catalog import ExpertRecords
from manager.cache.layout import check_sha
from manager.cache.maintenance import Maintenance
from manager.cache.records import FetchResult
from manager.errors import CacheError, IntegrityError
from manager.fs import fsync_dir, sha256_file

if TYPE_CHECKING:  # pragma: no cover
    from manager.client import RegistryClient

_HASH_CHUNK = 4 * 1024 * 1024


class ExpertCache(Maintenance, Budget, ExpertRecords):
    """``ExpertCache(root=None, budget=None)``: see :mod:`manager.cache` for its guarantees and
    :mod:`manager.cache.layout` for what it keeps where.

    ``root`` defaults to ``CORAL_CACHE_DIR``, ``budget`` (bytes, or a size string such
    as ``"4GB"``) to ``CORAL_CACHE_BUDGET``. ``verify_on_use`` is ``"auto"`` (size
    always, sha256 when the mtime moved), ``"always"`` or ``"size"``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str] | None = None,
        budget: int | str | None = None,
        *,
        verify_on_use: str = "auto",
    ) -> None:
        settings = constants.load()
        root_path = Path(root).expanduser() if root is not None else settings.cache_dir
        self.budget = constants.parse_size(budget, name="budget") if budget is not None else settings.cache_budget
        if verify_on_use not in ("auto", "always", "size"):
            raise CacheError(
                f"verify_on_use={verify_on_use!r} is not a mode",
                field="verify_on_use",
                fix="Use 'auto' (default), 'always' or 'size'.",
            )
        self.verify_on_use = verify_on_use
        super().__init__(root_path)

    def __enter__(self) -> ExpertCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ bytes in
    def add_file(
        self, src: str | os.PathLike[str], *, sha256: str | None = None, pin: bool = False, move: bool = False
    ) -> Path:
        """Put a local file in the cache (verified), e.g. an expert trained on this machine."""
        src = Path(src)
        sha = sha256_file(src)
        if sha256 is not None and sha != sha256:
            raise IntegrityError(f"{src} hashes to {sha}, not {sha256}", field="sha256")
        size = src.stat().st_size
        with self.blob_lock(sha):
            if self.path_for(sha, touch=True, verify=False) is None:
                self._make_room(sha, size)
                dest = self.blob_path(sha)
                dest.parent.mkdir(parents=True, exist_ok=True)
                tmp = dest.with_name(f".{sha}.{os.getpid()}.tmp")
                try:
                    if move:
                        os.replace(src, tmp)
                    else:
                        with open(src, "rb") as fi, open(tmp, "wb") as fo:
                            while chunk := fi.read(_HASH_CHUNK):
                                fo.write(chunk)
                            fo.flush()
                            os.fsync(fo.fileno())
                    os.chmod(tmp, 0o444)
                    os.replace(tmp, dest)
                    _fsync_dir(dest.parent)
                finally:
                    with contextlib.suppress(FileNotFoundError):
                        tmp.unlink()
                self._commit_blob(sha, size)
            if pin:
                self.pin(sha)
        return self.blob_path(sha)

    def fetch(
        self,
        expert: Mapping[str, Any],
        client: RegistryClient | None,
        *,
        pin: bool = False,
        progress: bool | None = None,
        rate_limit: int | None = None,
        registry: str = "",
    ) -> FetchResult:
        """The verified local blob of ``expert`` (an API record), downloading it if missing.

        Holds the blob's lock throughout, so concurrent pulls of the same expert download
        it once. ``client=None`` means offline: a miss raises OfflineError.
        """
        from manager.errors import OfflineError

        t0 = time.perf_counter()
        sha = check_sha(str(expert["sha256"]))
        size = int(expert["size_bytes"])
        with self.blob_lock(sha):
            tv = time.perf_counter()
            path = self.path_for(sha)
            verify_s = time.perf_counter() - tv
            if path is not None:
                self.record_expert(expert, registry=registry)
                if pin:
                    self.pin(sha)
                return FetchResult(path, sha, True, seconds=time.perf_counter() - t0, verify_seconds=verify_s)
            if client is None:
                raise OfflineError(
                    f"expert {expert.get('id')} ({sha[:12]}…) is not in the cache at {self.root} "
                    "and the registry is not used (offline)",
                )
            evicted = self._make_room(sha, size)  # CacheBudgetError here: nothing was requested yet
            try:
                result = client.download(
                    expert,
                    self.blob_path(sha).parent,
                    filename=sha,
                    partial_path=self.partial_path(sha),
                    progress=progress,
                    rate_limit=rate_limit,
                )
                try:
                    os.chmod(result.path, 0o444)
                    self._commit_blob(sha, size)
                except (CacheError, OSError):
                    # No row for it: put the verified bytes back where only a pull looks (module docstring).
                    with contextlib.suppress(OSError):
                        os.chmod(result.path, 0o644)
                        os.replace(result.path, self.partial_path(sha))
                    raise
            finally:
                self._release_reservation(sha)
            self.record_expert(expert, registry=registry)
            if pin:
                self.pin(sha)
            return FetchResult(
                result.path,
                sha,
                False,
                result.downloaded_bytes,
                result.resumed_from,
                evicted,
                time.perf_counter() - t0,
                verify_s + result.verify_seconds,
            )


def _fsync_dir(path: Path) -> None:
    # Best effort, as before the helper moved: some filesystems refuse fsync on a directory,
    # and the file itself is already fsynced.
    with contextlib.suppress(OSError):
        fsync_dir(path)


__all__ = ["ExpertCache"]
