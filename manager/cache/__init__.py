"""The robot's expert cache: content addressed, byte-budgeted, safe under concurrent processes.

``from manager.cache import ExpertCache`` (and the records it answers with). What is kept where
on disk is drawn in :mod:`manager.cache.layout`; each guarantee below is kept by one module:

* **Content addressed** (:mod:`~manager.cache.layout`, :mod:`~manager.cache.expert_cache`).
  A blob's name is the sha256 of its bytes. Two experts (or two registries) with the same
  bytes share one blob. A blob appears under ``blobs/`` only by ``rename`` of a fully
  written, fsynced, sha256-verified file, so a reader never sees a partial file there,
  whatever kills the writer.
* **Concurrent processes** (:mod:`~manager.cache.index`). The index is SQLite in WAL mode
  with a busy timeout (writers queue instead of failing; a crashed process leaves no torn
  index). Each download holds an exclusive ``fcntl.flock`` on ``locks/<sha256>.lock``: a
  second process pulling the same expert waits, then finds the blob and moves no bytes. No
  duplicate, no corrupt blob.
* **Byte budget** (:mod:`~manager.cache.budget`, ``CORAL_CACHE_BUDGET``): blobs plus
  downloads in flight never exceed it. Room is made by evicting the least recently *used*
  blobs first; pinned blobs and blobs a live process has marked active (the merged expert)
  are never evicted. A download that cannot fit even after evicting everything evictable is
  refused with :class:`~manager.errors.CacheBudgetError` *before* a byte is requested.
* **Integrity** (:mod:`~manager.cache.blobs`, :mod:`~manager.cache.maintenance`). Every use
  checks the blob's size (one ``stat``); the full sha256 when the blob is written, by
  ``coral-pull verify``, and on use whenever the file's mtime moved since it was verified.
  A blob that fails is deleted and fetched again by the next pull.
* **A disk that fills up** (:mod:`~manager.cache.expert_cache`). The partial file is kept
  for the next pull to resume, the reservation released, no row added; the error is
  :class:`~manager.errors.InsufficientDiskSpaceError` (``coral-pull`` exit 5), and the index
  and the files agree (``coral-pull verify`` is clean).
* **Offline** (:mod:`~manager.cache.catalog`). Nothing here touches the network: with
  ``CORAL_OFFLINE=1`` (or the registry unreachable) the resolver serves blobs and the
  per-backbone catalog snapshot (``catalogs`` table) from this cache.

The same choice as ``coral-pull sync --budget`` is made by :func:`manager.selection.select_for_budget`, a
pure function over the experts as the API returns them, which the registry's dashboard
reuses for its what-if control.
"""

from __future__ import annotations

from manager.cache.expert_cache import ExpertCache
from manager.cache.layout import SHA256_RE
from manager.cache.records import CachedBlob, FetchResult, Usage, VerifyReport

__all__ = ["SHA256_RE", "CachedBlob", "ExpertCache", "FetchResult", "Usage", "VerifyReport"]
