"""ExpertCache on real files and a real SQLite index: budget, LRU, pins, actives, integrity, processes."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from manager.cache import ExpertCache
from manager.errors import CacheBudgetError, CacheError, IntegrityError, NotFoundError
from manager.fs import sha256_file
from manager.selection import select_for_budget
from tests.support.server import REPO, base_env


def _blob(tmp: Path, name: str, size: int, seed: int = 0) -> Path:
    p = tmp / "src" / name
    p.parent.mkdir(exist_ok=True)
    p.write_bytes(hashlib.sha256(f"{name}{seed}".encode()).digest() * (size // 32) + b"x" * (size % 32))
    return p


def _sha(path: Path) -> str:
    return sha256_file(path)


def test_layout_and_roundtrip(tmp_path: Path) -> None:
    cache = ExpertCache(tmp_path / "c", budget="1MB")
    src = _blob(tmp_path, "a", 1000)
    path = cache.add_file(src)
    sha = _sha(src)
    assert path == tmp_path / "c" / "blobs" / sha[:2] / sha
    assert path.read_bytes() == src.read_bytes()
    assert not os.access(path, os.W_OK) or os.geteuid() == 0  # read-only blob
    assert (path.stat().st_mode & 0o222) == 0
    assert cache.path_for(sha) == path and cache.has(sha)
    assert cache.usage().used_bytes == 1000 and cache.usage().blob_count == 1
    # the same bytes again: still one blob
    cache.add_file(src)
    assert len(list((tmp_path / "c" / "blobs").glob("*/*"))) == 1


def test_lru_eviction_keeps_pinned_and_active(tmp_path: Path) -> None:
    cache = ExpertCache(tmp_path / "c", budget=3000)
    a, b, c, d = (_blob(tmp_path, n, 1000) for n in "abcd")
    for f in (a, b, c):
        cache.add_file(f)
        time.sleep(0.01)
    cache.pin(_sha(a))  # oldest, but pinned
    cache.mark_active(_sha(b))  # in use by this (live) process
    cache.touch(_sha(c))
    cache.add_file(d)  # needs 1000 bytes: a pinned, b active -> c goes although newest
    assert not cache.has(_sha(c))
    assert all(cache.has(_sha(f)) for f in (a, b, d))
    # plain LRU among evictable ones: release b; touch d; the next add evicts b (older use)
    cache.release(_sha(b))
    cache.touch(_sha(d))
    e = _blob(tmp_path, "e", 1000)
    cache.add_file(e)
    assert not cache.has(_sha(b)) and cache.has(_sha(d)) and cache.has(_sha(a))


def test_active_of_a_dead_process_does_not_protect(tmp_path: Path) -> None:
    root = tmp_path / "c"
    cache = ExpertCache(root, budget=2000)
    a = _blob(tmp_path, "a", 1000)
    cache.add_file(a)
    code = f"from manager.cache import ExpertCache; ExpertCache({str(root)!r}).mark_active({_sha(a)!r})"
    subprocess.run([sys.executable, "-c", code], check=True, env=base_env(), cwd=REPO)
    assert cache.usage().active_bytes == 0  # its pid is gone
    cache.add_file(_blob(tmp_path, "b", 1000))
    cache.add_file(_blob(tmp_path, "c", 1000))
    assert not cache.has(_sha(a))


def test_refused_before_anything_when_it_cannot_fit(tmp_path: Path) -> None:
    cache = ExpertCache(tmp_path / "c", budget=2500)
    a, b = _blob(tmp_path, "a", 1000), _blob(tmp_path, "b", 1000)
    cache.add_file(a, pin=True)
    cache.add_file(b, pin=True)
    with pytest.raises(CacheBudgetError, match="pinned") as info:
        cache.add_file(_blob(tmp_path, "c", 1000))
    assert "CORAL_CACHE_BUDGET" in str(info.value)
    assert cache.has(_sha(a)) and cache.has(_sha(b))  # nothing evicted for a refusal
    with pytest.raises(CacheBudgetError, match="budget is"):
        cache.plan_eviction(10_000)
    assert cache.usage().reserved_bytes == 0


def test_truncated_and_corrupted_blobs_are_detected_and_dropped(tmp_path: Path) -> None:
    cache = ExpertCache(tmp_path / "c", budget="1MB")
    a, b = _blob(tmp_path, "a", 4000), _blob(tmp_path, "b", 4000)
    pa, pb = cache.add_file(a), cache.add_file(b)
    # truncation: caught by the size check on every use
    pa.chmod(0o644)
    with open(pa, "r+b") as fh:
        fh.truncate(100)
    assert cache.path_for(_sha(a)) is None and not pa.exists()
    # same size, other bytes: the mtime moved, so the next use hashes and drops it
    pb.chmod(0o644)
    data = bytearray(pb.read_bytes())
    data[10] ^= 0xFF
    time.sleep(0.01)
    pb.write_bytes(bytes(data))
    assert cache.path_for(_sha(b)) is None and not pb.exists()
    assert cache.last_dropped is not None and cache.last_dropped[1] == "sha256 mismatch"


def test_verify_and_repair(tmp_path: Path) -> None:
    cache = ExpertCache(tmp_path / "c", budget="1MB")
    good, bad = _blob(tmp_path, "good", 3000), _blob(tmp_path, "bad", 3000)
    cache.add_file(good)
    pbad = cache.add_file(bad)
    st = pbad.stat()
    pbad.chmod(0o644)
    raw = bytearray(pbad.read_bytes())
    raw[0] ^= 1
    pbad.write_bytes(bytes(raw))
    os.utime(pbad, ns=(st.st_atime_ns, st.st_mtime_ns))  # bit rot keeps the mtime: only verify sees it
    assert cache.path_for(_sha(bad)) is not None  # the hot path trusts size + mtime (documented)
    # an intact orphan: a blob whose index row was lost
    orphan = _blob(tmp_path, "orphan", 500)
    osha = _sha(orphan)
    (cache.blobs_dir / osha[:2]).mkdir(exist_ok=True)
    (cache.blobs_dir / osha[:2] / osha).write_bytes(orphan.read_bytes())
    report = cache.verify()
    assert report.corrupt == [_sha(bad)] and report.ok == [_sha(good)] and report.adopted == [osha]
    report = cache.verify(repair=True)
    assert report.repaired == [_sha(bad)] and not cache.has(_sha(bad)) and cache.has(osha)
    assert cache.verify().corrupt == []


def test_rm_prune_and_refs(tmp_path: Path) -> None:
    cache = ExpertCache(tmp_path / "c", budget="1MB")
    files = [_blob(tmp_path, n, 1000) for n in "abc"]
    for i, f in enumerate(files):
        cache.add_file(f)
        cache.record_expert(
            {
                "id": 10 + i,
                "sha256": _sha(f),
                "task_instruction": f"task {i}",
                "backbone_hash": "b" * 64,
                "size_bytes": 1000,
            }
        )
        time.sleep(0.01)
    assert cache.resolve_ref("11") == _sha(files[1])
    assert cache.resolve_ref(_sha(files[2])[:10]) == _sha(files[2])
    with pytest.raises(NotFoundError):
        cache.resolve_ref("99")
    with pytest.raises(NotFoundError):
        cache.resolve_ref("not-a-ref!")
    cache.mark_active(_sha(files[0]))
    with pytest.raises(CacheError, match="in use"):
        cache.remove(_sha(files[0]))
    assert cache.remove(_sha(files[1])) == 1000
    # prune to 1000 bytes: the LRU evictable one goes, the active one stays
    cache.pin(_sha(files[2]))
    assert cache.prune(0) == []  # a pinned and an active blob: nothing may go
    cache.unpin(_sha(files[2]))
    assert cache.prune(1000) == [_sha(files[2])]
    stray = cache.partial_dir / ("0" * 64 + ".partial")
    stray.write_bytes(b"old")
    os.utime(stray, (1, 1))
    cache.prune()
    assert not stray.exists()
    with pytest.raises(IntegrityError):
        cache.blob_path("../etc/passwd")


def test_catalog_snapshot(tmp_path: Path) -> None:
    cache = ExpertCache(tmp_path / "c")
    assert cache.load_catalog("a" * 64) is None
    experts = [{"id": 1, "task_instruction": "put the bowl on the plate", "sha256": "f" * 64, "size_bytes": 3}]
    cache.save_catalog("a" * 64, experts, registry="http://r", etag='"x"')
    again = ExpertCache(tmp_path / "c")  # another process, same disk
    snap = again.load_catalog("a" * 64)
    assert snap is not None and snap[0] == experts and snap[2] == '"x"'


def _add_same(root: str, src: str, budget: int, q: mp.Queue) -> None:
    try:
        path = ExpertCache(root, budget=budget).add_file(src)
        q.put(str(path))
    except Exception as exc:  # pragma: no cover - reported to the parent
        q.put(f"error: {exc!r}")


def test_concurrent_processes_store_one_blob(tmp_path: Path) -> None:
    src = _blob(tmp_path, "big", 3_000_000)
    root = tmp_path / "c"
    ExpertCache(root, budget="10MB")
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    procs = [ctx.Process(target=_add_same, args=(str(root), str(src), 10_000_000, q)) for _ in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    results = {q.get(timeout=5) for _ in procs}
    assert len(results) == 1 and not next(iter(results)).startswith("error"), results
    blobs = [p for p in (root / "blobs").glob("*/*")]
    assert len(blobs) == 1 and _sha(blobs[0]) == _sha(src)
    cache = ExpertCache(root, budget="10MB")
    assert cache.usage().blob_count == 1 and cache.usage().used_bytes == 3_000_000


def _expert(i: int, task: str, rate: float | None, size: int, created: str, yanked: bool = False) -> dict:
    return {
        "id": i,
        "task_instruction": task,
        "success_rate": rate,
        "size_bytes": size,
        "created_at": created,
        "yanked": yanked,
        "sha256": f"{i:064x}",
    }


def test_select_for_budget_rule() -> None:
    experts = [
        _expert(1, "put the bowl on the plate", 0.60, 100, "2024-01-01T00:00:00Z"),
        _expert(2, "Put the bowl on the plate.", 0.80, 100, "2024-01-02T00:00:00Z"),  # same task, better
        _expert(3, "put the bowl on the plate", 0.80, 100, "2024-01-03T00:00:00Z"),  # tie: newer wins
        _expert(4, "turn on the stove", None, 50, "2024-02-01T00:00:00Z"),  # never evaluated: last
        _expert(5, "open the microwave", 0.95, 500, "2024-01-01T00:00:00Z"),  # best but large
        _expert(6, "close the microwave", 0.99, 80, "2024-01-01T00:00:00Z", yanked=True),
        _expert(7, "push the plate", 0.10, 60, "2024-01-01T00:00:00Z"),
    ]
    assert [e["id"] for e in select_for_budget(experts, 10_000)] == [5, 3, 7, 4]
    # 500 does not fit in 300: it is skipped and smaller ones behind it still go in
    assert [e["id"] for e in select_for_budget(experts, 300)] == [3, 7, 4]
    assert select_for_budget(experts, 0) == []
