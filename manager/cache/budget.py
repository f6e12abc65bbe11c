"""The byte budget (``CORAL_CACHE_BUDGET``): blobs plus downloads in flight never exceed it.

Room is made by evicting the least recently *used* blobs first; pinned blobs and blobs a
live process has marked active (the merged expert) are never evicted. A download that
cannot fit even after evicting everything evictable is refused with
:class:`~manager.errors.CacheBudgetError` *before* a byte is requested. Bytes on their way
in are reserved in the index (``reservations``, per process), so two processes filling the
cache at once cannot overshoot it together.

Which experts a robot *keeps* under a budget (``coral-pull sync --budget``) is a different
question, answered by :func:`manager.selection.select_for_budget`; this module only decides
what to evict when bytes arrive.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Sequence

from manager.cache.index import CacheIndex, pid_alive
from manager.cache.records import Usage
from manager.constants import format_size
from manager.errors import CacheBudgetError, CacheError


class Budget(CacheIndex):
    """Usage, reservations and LRU eviction against ``budget`` bytes."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        super().__init__(root)
        #: Reservations this process could not delete (the index could not be written); retried by the next fetch.
        self._stale_reservations: set[str] = set()

    def usage(self) -> Usage:
        active = self._active_shas()
        rows = self._rows("SELECT sha256, size, pinned FROM blobs")
        used = sum(int(r["size"]) for r in rows)
        pinned = sum(int(r["size"]) for r in rows if r["pinned"])
        act = sum(int(r["size"]) for r in rows if r["sha256"] in active and not r["pinned"])
        reserved = self._reserved_bytes()
        return Usage(used, self.budget, len(rows), pinned, act, reserved)

    def _reserved_bytes(self, exclude_sha: str | None = None) -> int:
        total = 0
        for r in self._rows("SELECT sha256, pid, size FROM reservations"):
            if r["sha256"] == exclude_sha or not pid_alive(int(r["pid"])):
                continue
            total += int(r["size"])
        return total

    def plan_eviction(self, size: int, *, exclude: Sequence[str] = ()) -> list[str]:
        """The blobs to evict (LRU first) so ``size`` more bytes fit; raises if they cannot."""
        if size > self.budget:
            raise CacheBudgetError(
                f"the expert is {format_size(size)} but the cache budget is {format_size(self.budget)}",
                field="CORAL_CACHE_BUDGET",
                fix=f"Raise CORAL_CACHE_BUDGET (or --budget) to at least {format_size(size)}.",
            )
        active = self._active_shas()
        rows = self._rows("SELECT sha256, size, pinned, last_used FROM blobs ORDER BY last_used ASC")
        used = sum(int(r["size"]) for r in rows) + self._reserved_bytes(exclude_sha=exclude[0] if exclude else None)
        need = used + size - self.budget
        plan: list[str] = []
        for r in rows:
            if need <= 0:
                break
            if r["pinned"] or r["sha256"] in active or r["sha256"] in exclude:
                continue
            plan.append(r["sha256"])
            need -= int(r["size"])
        if need > 0:
            keep = sum(int(r["size"]) for r in rows if r["pinned"] or r["sha256"] in active)
            raise CacheBudgetError(
                f"cannot fit {format_size(size)} in the cache budget of {format_size(self.budget)}: "
                f"{format_size(keep)} is pinned or in use by a running process, "
                f"{format_size(self._reserved_bytes())} is being downloaded",
                field="CORAL_CACHE_BUDGET",
            )
        return plan

    def _make_room(self, sha: str, size: int) -> list[str]:
        """Evict for ``size`` bytes and reserve them for this process, atomically w.r.t. others."""
        with self._tx() as db:
            plan = self.plan_eviction(size, exclude=(sha,))
            for victim in plan:
                db.execute("DELETE FROM blobs WHERE sha256 = ?", (victim,))
            db.execute(
                "INSERT OR REPLACE INTO reservations (sha256, pid, size, created_at) VALUES (?, ?, ?, ?)",
                (sha, os.getpid(), size, time.time()),
            )
        for victim in plan:  # rows are gone (committed); the files follow
            path = self.blob_path(victim)
            with contextlib.suppress(FileNotFoundError):
                path.chmod(0o644)
                path.unlink()
        return plan

    def _release_reservation(self, sha: str) -> None:
        """Best effort: on a full disk the index may refuse even a delete; the next fetch retries it
        (a reservation of a live process only counts against the budget, it keeps nothing)."""
        try:
            with self._tx() as db:
                db.execute("DELETE FROM reservations WHERE sha256 = ? AND pid = ?", (sha, os.getpid()))
                for stale in self._stale_reservations - {sha}:
                    db.execute("DELETE FROM reservations WHERE sha256 = ? AND pid = ?", (stale, os.getpid()))
        except CacheError:
            self._stale_reservations.add(sha)
        else:
            self._stale_reservations.clear()


__all__ = ["Budget"]
