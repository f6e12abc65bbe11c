"""Looking after a cache: listing, resolving references, removal, pruning and the full verify.

What ``coral-pull ls``, ``rm``, ``prune`` and ``verify`` do. ``verify`` hashes every blob (the
periodic check for silent bit rot) and, with ``repair``, deletes corrupt or missing ones (the
next pull fetches them again) and adopts intact files whose row was lost.
"""

from __future__ import annotations

import contextlib
import json
import re
import time
from typing import Any

from manager.cache.blobs import BlobStore
from manager.cache.layout import SHA256_RE, check_sha
from manager.cache.records import CachedBlob, VerifyReport
from manager.errors import CacheError, NotFoundError
from manager.fs import sha256_file


class Maintenance(BlobStore):
    """The whole-cache operations, over the blobs and their rows."""

    def entries(self) -> list[CachedBlob]:
        active = self._active_shas()
        by_sha: dict[str, list[dict[str, Any]]] = {}
        for row in self._rows("SELECT sha256, registry, record FROM experts"):
            rec = json.loads(row["record"])
            rec["registry"] = row["registry"]
            by_sha.setdefault(row["sha256"], []).append(rec)
        out = []
        for r in self._rows("SELECT * FROM blobs ORDER BY last_used DESC"):
            sha = r["sha256"]
            out.append(
                CachedBlob(
                    sha,
                    int(r["size"]),
                    self.blob_path(sha),
                    float(r["last_used"]),
                    int(r["use_count"]),
                    bool(r["pinned"]),
                    sha in active,
                    r["verified_at"],
                    tuple(by_sha.get(sha, ())),
                )
            )
        return out

    def resolve_ref(self, ref: str) -> str:
        """An expert id, a sha256 or a unique sha256 prefix (>= 8 hex) -> the blob's sha256."""
        ref = ref.strip().lower()
        if ref.isdigit():
            rows = self._rows("SELECT sha256 FROM experts WHERE id = ?", (int(ref),))
            shas = {r["sha256"] for r in rows}
        elif re.fullmatch(r"[0-9a-f]{8,64}", ref):
            rows = self._rows("SELECT sha256 FROM blobs WHERE sha256 LIKE ?", (ref + "%",))
            shas = {r["sha256"] for r in rows}
            shas |= {r["sha256"] for r in self._rows("SELECT sha256 FROM experts WHERE sha256 LIKE ?", (ref + "%",))}
        else:
            raise NotFoundError(
                f"{ref!r} is neither an expert id nor a sha256",
                field="ref",
                fix="Pass an expert id (digits) or a sha256 (or its first 8+ hex digits); `coral-pull ls` lists them.",
            )
        if not shas:
            raise NotFoundError(
                f"no cached expert matches {ref!r}", field="ref", fix="`coral-pull ls` lists the cached experts."
            )
        if len(shas) > 1:
            raise NotFoundError(
                f"{ref!r} matches several blobs: {', '.join(sorted(s[:12] for s in shas))}",
                field="ref",
                fix="Give more digits of the sha256.",
            )
        return shas.pop()

    def remove(self, sha256: str, *, force: bool = False) -> int:
        """Delete a blob (and its partial) from the cache; returns the bytes freed."""
        sha = check_sha(sha256)
        if not force and sha in self._active_shas():
            raise CacheError(
                f"blob {sha[:12]}… is in use by a running process (the merged expert)",
                field="sha256",
                fix="Deactivate the expert or stop that process first, or pass --force.",
            )
        with self.blob_lock(sha):
            row = self._blob_row(sha)
            freed = int(row["size"]) if row else 0
            if row is None and not self.blob_path(sha).exists() and not self.partial_path(sha).exists():
                raise NotFoundError(
                    f"blob {sha[:12]}… is not in the cache at {self.root}",
                    field="sha256",
                    fix="`coral-pull ls` lists what the cache holds.",
                )
            with self._tx() as db:
                db.execute("DELETE FROM blobs WHERE sha256 = ?", (sha,))
                db.execute("DELETE FROM active WHERE sha256 = ?", (sha,))
            for path in (self.blob_path(sha), self.partial_path(sha)):
                with contextlib.suppress(FileNotFoundError):
                    path.chmod(0o644)
                    path.unlink()
        return freed

    def prune(self, budget: int | None = None, *, partials_older_than: float = 7 * 86400) -> list[str]:
        """Evict LRU blobs until usage fits ``budget`` (default: the cache budget); drop old partials,
        orphan files and rows whose file is gone. Returns the evicted sha256s."""
        target = self.budget if budget is None else int(budget)
        active = self._active_shas()
        evicted: list[str] = []
        used = sum(int(r["size"]) for r in self._rows("SELECT size FROM blobs"))
        for r in self._rows("SELECT sha256, size, pinned FROM blobs ORDER BY last_used ASC"):
            if used <= target:
                break
            if r["pinned"] or r["sha256"] in active:
                continue
            self.remove(r["sha256"], force=True)
            evicted.append(r["sha256"])
            used -= int(r["size"])
        now = time.time()
        for p in self.partial_dir.glob("*.partial"):
            with contextlib.suppress(FileNotFoundError):
                if now - p.stat().st_mtime > partials_older_than:
                    p.unlink()
        known = {r["sha256"] for r in self._rows("SELECT sha256 FROM blobs")}
        for p in self.blobs_dir.glob("*/*"):
            if p.name.startswith("."):
                if now - p.stat().st_mtime > 3600:  # a temp file of a writer that died
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
                continue
            if p.name not in known:
                with contextlib.suppress(FileNotFoundError):
                    p.chmod(0o644)
                    p.unlink()
        for sha in known:
            if not self.blob_path(sha).exists():
                self._forget_blob(sha)
        return evicted

    def verify(self, *, repair: bool = False) -> VerifyReport:
        """Hash every blob. Corrupt or missing ones are reported; ``repair`` deletes them
        (the next pull fetches them again) and adopts intact orphan files into the index."""
        ok, corrupt, missing, adopted, repaired = [], [], [], [], []
        for r in self._rows("SELECT sha256, size FROM blobs"):
            sha = r["sha256"]
            path = self.blob_path(sha)
            if not path.exists():
                missing.append(sha)
                if repair:
                    self._forget_blob(sha)
                    repaired.append(sha)
                continue
            if path.stat().st_size != int(r["size"]) or sha256_file(path) != sha:
                corrupt.append(sha)
                if repair:
                    with self.blob_lock(sha):
                        self._drop_blob(sha, "verify")
                    repaired.append(sha)
                continue
            with self._tx() as db:
                db.execute(
                    "UPDATE blobs SET verified_at = ?, mtime_ns = ? WHERE sha256 = ?",
                    (time.time(), path.stat().st_mtime_ns, sha),
                )
            ok.append(sha)
        known = {r["sha256"] for r in self._rows("SELECT sha256 FROM blobs")}
        for p in self.blobs_dir.glob("*/*"):
            if p.name.startswith(".") or p.name in known or not SHA256_RE.match(p.name):
                continue
            # An intact file whose row was lost (e.g. power cut between rename and commit).
            if sha256_file(p) == p.name:
                if repair:
                    self._commit_blob(p.name, p.stat().st_size)
                adopted.append(p.name)
            elif repair:
                with contextlib.suppress(FileNotFoundError):
                    p.chmod(0o644)
                    p.unlink()
                corrupt.append(p.name)
        return VerifyReport(ok, corrupt, missing, adopted, repaired)


__all__ = ["Maintenance"]
