"""The robot's expert cache: content addressed, byte-budgeted, safe under concurrent processes.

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

Guarantees
----------
* **Content addressed.** A blob's name is the sha256 of its bytes. Two experts (or two
  registries) with the same bytes share one blob. A blob appears under ``blobs/`` only
  by ``rename`` of a fully written, fsynced, sha256-verified file, so a reader never sees
  a partial file there, whatever kills the writer.
* **Concurrent processes.** The index is SQLite in WAL mode with a busy timeout
  (writers queue instead of failing; a crashed process leaves no torn index). Each
  download holds an exclusive ``fcntl.flock`` on ``locks/<sha256>.lock``: a second
  process pulling the same expert waits, then finds the blob and moves no bytes. No
  duplicate, no corrupt blob.
* **Byte budget** (``CORAL_CACHE_BUDGET``): blobs plus downloads in flight never exceed
  it. Room is made by evicting the least recently *used* blobs first; pinned blobs and
  blobs a live process has marked active (the merged expert) are never evicted. A
  download that cannot fit even after evicting everything evictable is refused with
  :class:`~manager.errors.CacheBudgetError` *before* a byte is requested.
* **Integrity.** Every use checks the blob's size (one ``stat``). The full sha256 is
  checked when the blob is written (while downloading), by ``coral-pull verify``, and on
  use whenever the file's mtime differs from the one recorded at verification (it was
  written to since: in doubt, hash). Hashing 26 MB costs ~30-60 ms on a robot CPU, too
  much for every switch inside a control loop, and the size+mtime check catches
  truncation and in-place writes for the price of a ``stat``; silent bit rot is what the
  periodic ``verify`` is for (``verify_on_use="always"`` hashes on every use). A blob
  that fails is deleted and fetched again by the next pull.
* **A disk that fills up.** A download cut by a full disk keeps its partial file (a
  prefix of the right bytes, under ``partial/``, never served) for the next pull to
  resume, releases its budget reservation and adds no index row; an index write that
  fails for the same reason moves a verified blob back to ``partial/`` rather than
  leaving a file the index does not know. Either way the error is
  :class:`~manager.errors.InsufficientDiskSpaceError` (``coral-pull`` exit 5), and
  the index and the files agree (``coral-pull verify`` is clean).
* **Offline.** Nothing here touches the network: with ``CORAL_OFFLINE=1`` (or the
  registry unreachable) the resolver serves blobs and the per-backbone catalog snapshot
  (``catalogs`` table) from this cache.

The same choice as ``coral-pull sync --budget`` is made by :func:`manager.selection.select_for_budget`, a
pure function over the experts as the API returns them, which the registry's dashboard
reuses for its what-if control.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from filelock import FileLock

from manager import constants
from manager.constants import format_size
from manager.errors import CacheBudgetError, CacheError, InsufficientDiskSpaceError, IntegrityError, NotFoundError
from manager.fs import fsync_dir, sha256_file
from manager.text import normalize_instruction

if TYPE_CHECKING:  # pragma: no cover
    from manager.client import RegistryClient

SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
_HASH_CHUNK = 4 * 1024 * 1024
_SQLITE_FULL = 13  # SQLite's primary result code for "database or disk is full"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS blobs (
    sha256      TEXT PRIMARY KEY,
    size        INTEGER NOT NULL,
    added_at    REAL NOT NULL,
    last_used   REAL NOT NULL,
    use_count   INTEGER NOT NULL DEFAULT 0,
    pinned      INTEGER NOT NULL DEFAULT 0,
    verified_at REAL,
    mtime_ns    INTEGER
);
CREATE INDEX IF NOT EXISTS blobs_lru ON blobs (pinned, last_used);
CREATE TABLE IF NOT EXISTS experts (
    registry    TEXT NOT NULL,
    id          INTEGER NOT NULL,
    sha256      TEXT NOT NULL,
    backbone_hash TEXT,
    normalized_instruction TEXT,
    record      TEXT NOT NULL,
    updated_at  REAL NOT NULL,
    PRIMARY KEY (registry, id)
);
CREATE INDEX IF NOT EXISTS experts_sha ON experts (sha256);
CREATE INDEX IF NOT EXISTS experts_task ON experts (backbone_hash, normalized_instruction);
CREATE TABLE IF NOT EXISTS catalogs (
    registry    TEXT NOT NULL,
    backbone_hash TEXT NOT NULL,
    fetched_at  REAL NOT NULL,
    etag        TEXT,
    experts     TEXT NOT NULL,
    PRIMARY KEY (registry, backbone_hash)
);
CREATE TABLE IF NOT EXISTS reservations (
    sha256      TEXT NOT NULL,
    pid         INTEGER NOT NULL,
    size        INTEGER NOT NULL,
    created_at  REAL NOT NULL,
    PRIMARY KEY (sha256, pid)
);
CREATE TABLE IF NOT EXISTS active (
    sha256      TEXT NOT NULL,
    pid         INTEGER NOT NULL,
    since       REAL NOT NULL,
    PRIMARY KEY (sha256, pid)
);
"""


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# --------------------------------------------------------------------------- records
@dataclass(frozen=True)
class CachedBlob:
    """One blob of the cache with what the index knows about it."""

    sha256: str
    size: int
    path: Path
    last_used: float
    use_count: int
    pinned: bool
    active: bool
    verified_at: float | None
    experts: tuple[dict[str, Any], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "sha256": self.sha256, "size": self.size, "path": str(self.path), "last_used": self.last_used,
            "use_count": self.use_count, "pinned": self.pinned, "active": self.active, "verified_at": self.verified_at,
            "experts": list(self.experts),
        }


@dataclass(frozen=True)
class Usage:
    used_bytes: int
    budget_bytes: int
    blob_count: int
    pinned_bytes: int
    active_bytes: int
    reserved_bytes: int

    @property
    def free_bytes(self) -> int:
        return max(0, self.budget_bytes - self.used_bytes - self.reserved_bytes)


@dataclass
class FetchResult:
    """What ``ExpertCache.fetch`` did: the blob's path and whether bytes moved."""

    path: Path
    sha256: str
    cache_hit: bool
    downloaded_bytes: int = 0
    resumed_from: int = 0
    evicted: list[str] = field(default_factory=list)
    seconds: float = 0.0
    verify_seconds: float = 0.0  # the integrity check's share of ``seconds``


@dataclass(frozen=True)
class VerifyReport:
    ok: list[str]
    corrupt: list[str]
    missing: list[str]
    adopted: list[str]
    repaired: list[str]


# --------------------------------------------------------------------------- cache
class ExpertCache:
    """``ExpertCache(root=None, budget=None)``: see the module docstring for layout and guarantees.

    ``root`` defaults to ``CORAL_CACHE_DIR``, ``budget`` (bytes, or a size string such
    as ``"4GB"``) to ``CORAL_CACHE_BUDGET``. ``verify_on_use`` is ``"auto"`` (size
    always, sha256 when the mtime moved), ``"always"`` or ``"size"``.
    """

    def __init__(self, root: str | os.PathLike[str] | None = None, budget: int | str | None = None, *,
                 verify_on_use: str = "auto") -> None:
        settings = constants.load()
        self.root = Path(root).expanduser() if root is not None else settings.cache_dir
        self.budget = constants.parse_size(budget, name="budget") if budget is not None else settings.cache_budget
        if verify_on_use not in ("auto", "always", "size"):
            raise CacheError(f"verify_on_use={verify_on_use!r} is not a mode", field="verify_on_use",
                             fix="Use 'auto' (default), 'always' or 'size'.")
        self.verify_on_use = verify_on_use
        self.blobs_dir = self.root / "blobs"
        self.partial_dir = self.root / "partial"
        self.locks_dir = self.root / "locks"
        for d in (self.root, self.blobs_dir, self.partial_dir, self.locks_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.index_path = self.root / "index.sqlite"
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.index_path, timeout=60.0, isolation_level=None, check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA busy_timeout = 60000")
        with contextlib.suppress(sqlite3.OperationalError):
            self._db.execute("PRAGMA journal_mode = WAL")
        self._db.execute("PRAGMA synchronous = NORMAL")
        self._depth = 0
        #: Reservations this process could not delete (the index could not be written); retried by the next fetch.
        self._stale_reservations: set[str] = set()
        with self._tx():
            for stmt in _SCHEMA.strip().split(";"):
                if stmt.strip():
                    self._db.execute(stmt)

    # ------------------------------------------------------------------ plumbing
    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> ExpertCache:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """One write transaction, taken up front (BEGIN IMMEDIATE) so concurrent writers queue.

        Re-entrant: a nested use joins the outer transaction.
        """
        with self._lock:
            if self._depth:
                self._depth += 1
                try:
                    yield self._db
                finally:
                    self._depth -= 1
                return
            try:
                self._db.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                raise self._index_error(exc) from exc
            self._depth = 1
            try:
                yield self._db
            except BaseException as exc:
                # SQLite may have rolled back by itself already (a full disk, an I/O error).
                with contextlib.suppress(sqlite3.Error):
                    self._db.execute("ROLLBACK")
                if isinstance(exc, sqlite3.OperationalError):
                    raise self._index_error(exc) from exc
                raise
            else:
                try:
                    self._db.execute("COMMIT")
                except sqlite3.OperationalError as exc:
                    with contextlib.suppress(sqlite3.Error):
                        self._db.execute("ROLLBACK")
                    raise self._index_error(exc) from exc
            finally:
                self._depth = 0

    def _index_error(self, exc: sqlite3.Error) -> CacheError:
        code = getattr(exc, "sqlite_errorcode", None)
        if isinstance(code, int) and code & 0xFF == _SQLITE_FULL:
            free = _free_bytes(self.root)
            return InsufficientDiskSpaceError(
                f"the cache index {self.index_path} could not be written: the disk is full ({exc}; "
                f"{format_size(free)} free); nothing was changed",
                field="CORAL_CACHE_DIR",
            )
        return CacheError(f"the cache index {self.index_path} could not be written ({exc}); nothing was changed",
                          field="CORAL_CACHE_DIR",
                          fix="Another process may hold it locked, or the disk is failing; retry, then `coral-pull verify`.")

    def _rows(self, sql: str, params: Sequence[Any] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return list(self._db.execute(sql, params))

    def blob_path(self, sha256: str) -> Path:
        sha = _check_sha(sha256)
        return self.blobs_dir / sha[:2] / sha

    def partial_path(self, sha256: str) -> Path:
        return self.partial_dir / f"{_check_sha(sha256)}.partial"

    @contextlib.contextmanager
    def blob_lock(self, sha256: str) -> Iterator[None]:
        """Exclusive per-blob lock across processes (an flock: released by the kernel if we die)."""
        with FileLock(self.locks_dir / f"{_check_sha(sha256)}.lock", mode=0o644):
            yield

    # ------------------------------------------------------------------ metadata
    def record_expert(self, expert: Mapping[str, Any], *, registry: str = "") -> None:
        """Remember an expert's record (as the API returns it), keyed by (registry, id)."""
        rec = dict(expert)
        norm = rec.get("normalized_instruction") or normalize_instruction(str(rec.get("task_instruction", "")))
        with self._tx() as db:
            db.execute(
                "INSERT INTO experts (registry, id, sha256, backbone_hash, normalized_instruction, record, updated_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (registry, id) DO UPDATE SET sha256=excluded.sha256, "
                "backbone_hash=excluded.backbone_hash, normalized_instruction=excluded.normalized_instruction, "
                "record=excluded.record, updated_at=excluded.updated_at",
                (registry, int(rec["id"]), str(rec["sha256"]), rec.get("backbone_hash"), norm,
                 json.dumps(rec, default=str), time.time()),
            )

    def experts(self, *, sha256: str | None = None, expert_id: int | None = None, backbone_hash: str | None = None,
                registry: str | None = None) -> list[dict[str, Any]]:
        """Known expert records, filtered; those whose blob is cached carry ``"cached": True``."""
        sql = "SELECT e.record, e.registry, b.sha256 AS have FROM experts e LEFT JOIN blobs b ON b.sha256 = e.sha256"
        params: list[Any] = []
        where = []
        if sha256 is not None:
            where.append("e.sha256 = ?")
            params.append(sha256)
        if expert_id is not None:
            where.append("e.id = ?")
            params.append(int(expert_id))
        if backbone_hash is not None:
            where.append("e.backbone_hash = ?")
            params.append(backbone_hash)
        if registry is not None:
            where.append("e.registry = ?")
            params.append(registry)
        if where:
            sql += " WHERE " + " AND ".join(where)
        out = []
        for row in self._rows(sql + " ORDER BY e.id", params):
            rec = json.loads(row["record"])
            rec["cached"] = row["have"] is not None
            rec["registry"] = row["registry"]
            out.append(rec)
        return out

    def save_catalog(self, backbone_hash: str, experts: Sequence[Mapping[str, Any]], *, registry: str = "",
                     etag: str | None = None) -> None:
        """The catalog snapshot of a backbone, so routing works with no network."""
        with self._tx() as db:
            db.execute(
                "INSERT INTO catalogs (registry, backbone_hash, fetched_at, etag, experts) VALUES (?, ?, ?, ?, ?) "
                "ON CONFLICT (registry, backbone_hash) DO UPDATE SET fetched_at=excluded.fetched_at, etag=excluded.etag, "
                "experts=excluded.experts",
                (registry, backbone_hash, time.time(), etag, json.dumps(list(experts), default=str)),
            )

    def load_catalog(self, backbone_hash: str, *, registry: str | None = None) -> tuple[list[dict[str, Any]], float, str | None] | None:
        """``(experts, fetched_at, etag)`` of the newest snapshot (any registry unless named), or None."""
        sql = "SELECT experts, fetched_at, etag FROM catalogs WHERE backbone_hash = ?"
        params: list[Any] = [backbone_hash]
        if registry is not None:
            sql += " AND registry = ?"
            params.append(registry)
        rows = self._rows(sql + " ORDER BY fetched_at DESC LIMIT 1", params)
        if not rows:
            return None
        return json.loads(rows[0]["experts"]), float(rows[0]["fetched_at"]), rows[0]["etag"]

    # ------------------------------------------------------------------ blobs
    def _blob_row(self, sha256: str) -> sqlite3.Row | None:
        rows = self._rows("SELECT * FROM blobs WHERE sha256 = ?", (sha256,))
        return rows[0] if rows else None

    def _active_shas(self) -> set[str]:
        live: set[str] = set()
        dead: list[tuple[str, int]] = []
        for row in self._rows("SELECT sha256, pid FROM active"):
            if _pid_alive(int(row["pid"])):
                live.add(row["sha256"])
            else:
                dead.append((row["sha256"], int(row["pid"])))
        if dead:
            with self._tx() as db:
                db.executemany("DELETE FROM active WHERE sha256 = ? AND pid = ?", dead)
        return live

    def path_for(self, sha256: str, *, touch: bool = True, verify: bool | None = None) -> Path | None:
        """The blob's path if it is cached and intact, else None (a bad blob is dropped).

        ``verify=None`` follows ``verify_on_use``; ``True`` forces a full sha256.
        """
        sha = _check_sha(sha256)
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
        must_hash = verify is True or (verify is None and (
            self.verify_on_use == "always"
            or (self.verify_on_use == "auto" and (row["verified_at"] is None or row["mtime_ns"] != st.st_mtime_ns))
        ))
        if must_hash:
            if sha256_file(path) != sha:
                self._drop_blob(sha, "sha256 mismatch")
                return None
            with self._tx() as db:
                db.execute("UPDATE blobs SET verified_at = ?, mtime_ns = ? WHERE sha256 = ?", (time.time(), st.st_mtime_ns, sha))
        if touch:
            self.touch(sha)
        return path

    def touch(self, sha256: str) -> None:
        """Mark a blob used now (the LRU clock)."""
        with self._tx() as db:
            db.execute("UPDATE blobs SET last_used = ?, use_count = use_count + 1 WHERE sha256 = ?", (time.time(), sha256))

    def has(self, sha256: str) -> bool:
        return self.path_for(sha256, touch=False, verify=False) is not None

    def _forget_blob(self, sha: str) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM blobs WHERE sha256 = ?", (sha,))

    def _drop_blob(self, sha: str, why: str) -> None:
        """A blob that failed its check: delete file and row (the next pull fetches it again)."""
        path = self.blob_path(sha)
        with contextlib.suppress(FileNotFoundError):
            path.chmod(0o644)
            path.unlink()
        self._forget_blob(sha)
        self.last_dropped = (sha, why)

    last_dropped: tuple[str, str] | None = None

    def add_file(self, src: str | os.PathLike[str], *, sha256: str | None = None, pin: bool = False, move: bool = False) -> Path:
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

    def _commit_blob(self, sha: str, size: int) -> None:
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

    # ------------------------------------------------------------------ budget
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
            if r["sha256"] == exclude_sha or not _pid_alive(int(r["pid"])):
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

    # ------------------------------------------------------------------ fetch
    def fetch(self, expert: Mapping[str, Any], client: RegistryClient | None, *, pin: bool = False,
              progress: bool | None = None, rate_limit: int | None = None, registry: str = "") -> FetchResult:
        """The verified local blob of ``expert`` (an API record), downloading it if missing.

        Holds the blob's lock throughout, so concurrent pulls of the same expert download
        it once. ``client=None`` means offline: a miss raises OfflineError.
        """
        from manager.errors import OfflineError

        t0 = time.perf_counter()
        sha = _check_sha(str(expert["sha256"]))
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
                    f"expert {expert.get('id')} ({sha[:12]}…) is not in the cache at {self.root} and the registry is not used (offline)",
                )
            evicted = self._make_room(sha, size)  # CacheBudgetError here: nothing was requested yet
            try:
                result = client.download(expert, self.blob_path(sha).parent, filename=sha,
                                         partial_path=self.partial_path(sha), progress=progress, rate_limit=rate_limit)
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
            return FetchResult(result.path, sha, False, result.downloaded_bytes, result.resumed_from, evicted,
                               time.perf_counter() - t0, verify_s + result.verify_seconds)

    # ------------------------------------------------------------------ pins / actives
    def pin(self, sha256: str) -> None:
        with self._tx() as db:
            db.execute("UPDATE blobs SET pinned = 1 WHERE sha256 = ?", (_check_sha(sha256),))

    def unpin(self, sha256: str) -> None:
        with self._tx() as db:
            db.execute("UPDATE blobs SET pinned = 0 WHERE sha256 = ?", (_check_sha(sha256),))

    def mark_active(self, sha256: str, *, exclusive: bool = True) -> None:
        """This process is using the blob (merged into its model): never evict it while we live.

        ``exclusive`` releases this process's other actives first (one merged expert at a time).
        """
        with self._tx() as db:
            if exclusive:
                db.execute("DELETE FROM active WHERE pid = ?", (os.getpid(),))
            db.execute("INSERT OR REPLACE INTO active (sha256, pid, since) VALUES (?, ?, ?)",
                       (_check_sha(sha256), os.getpid(), time.time()))

    def release(self, sha256: str | None = None) -> None:
        with self._tx() as db:
            if sha256 is None:
                db.execute("DELETE FROM active WHERE pid = ?", (os.getpid(),))
            else:
                db.execute("DELETE FROM active WHERE sha256 = ? AND pid = ?", (sha256, os.getpid()))

    # ------------------------------------------------------------------ listing / removal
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
            out.append(CachedBlob(sha, int(r["size"]), self.blob_path(sha), float(r["last_used"]), int(r["use_count"]),
                                  bool(r["pinned"]), sha in active, r["verified_at"], tuple(by_sha.get(sha, ()))))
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
            raise NotFoundError(f"{ref!r} is neither an expert id nor a sha256", field="ref",
                                fix="Pass an expert id (digits) or a sha256 (or its first 8+ hex digits); `coral-pull ls` lists them.")
        if not shas:
            raise NotFoundError(f"no cached expert matches {ref!r}", field="ref", fix="`coral-pull ls` lists the cached experts.")
        if len(shas) > 1:
            raise NotFoundError(f"{ref!r} matches several blobs: {', '.join(sorted(s[:12] for s in shas))}", field="ref",
                                fix="Give more digits of the sha256.")
        return shas.pop()

    def remove(self, sha256: str, *, force: bool = False) -> int:
        """Delete a blob (and its partial) from the cache; returns the bytes freed."""
        sha = _check_sha(sha256)
        if not force and sha in self._active_shas():
            raise CacheError(f"blob {sha[:12]}… is in use by a running process (the merged expert)", field="sha256",
                             fix="Deactivate the expert or stop that process first, or pass --force.")
        with self.blob_lock(sha):
            row = self._blob_row(sha)
            freed = int(row["size"]) if row else 0
            if row is None and not self.blob_path(sha).exists() and not self.partial_path(sha).exists():
                raise NotFoundError(f"blob {sha[:12]}… is not in the cache at {self.root}", field="sha256",
                                    fix="`coral-pull ls` lists what the cache holds.")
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
                db.execute("UPDATE blobs SET verified_at = ?, mtime_ns = ? WHERE sha256 = ?",
                           (time.time(), path.stat().st_mtime_ns, sha))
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


def _check_sha(sha256: str) -> str:
    sha = sha256.strip().lower()
    if not SHA256_RE.match(sha):
        raise IntegrityError(f"{sha256!r} is not a sha256 (64 hex digits)", field="sha256",
                             fix="Pass the expert's sha256 as the registry lists it.")
    return sha


def _free_bytes(path: Path) -> int:
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return 0


def _fsync_dir(path: Path) -> None:
    # Best effort, as before the helper moved: some filesystems refuse fsync on a directory,
    # and the file itself is already fsynced.
    with contextlib.suppress(OSError):
        fsync_dir(path)
