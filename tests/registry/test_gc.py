"""``coral gc`` removes blobs without rows and dead uploads' temp files, never what an upload in flight needs."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from registry.db import Database
from registry.gc import collect_garbage
from registry.settings import Settings
from registry.store import GcReport
from registry.store.local import LocalBlobStore
from tests.registry.conftest import Reg

HOUR = 3600


def plant_orphan(reg: Reg, content: bytes, *, age_s: float) -> Path:
    sha = hashlib.sha256(content).hexdigest()
    path = reg.blob_root / sha[:2] / sha[2:4] / sha
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    old = time.time() - age_s
    os.utime(path, (old, old))
    return path


def plant_temp(reg: Reg, name: str, *, age_s: float) -> Path:
    path = reg.blob_root / ".incoming" / name
    path.write_bytes(b"partial upload")
    old = time.time() - age_s
    os.utime(path, (old, old))
    return path


def test_gc_removes_old_orphans_and_stale_temp_files(reg: Reg) -> None:
    kept = reg.upload_ok(reg.expert_file(), None)
    kept_path = reg.blob_root / kept["sha256"][:2] / kept["sha256"][2:4] / kept["sha256"]
    os.utime(kept_path, (time.time() - 2 * HOUR,) * 2)  # old, but referenced
    old_orphan = plant_orphan(reg, os.urandom(1000), age_s=2 * HOUR)
    young_orphan = plant_orphan(reg, os.urandom(1000), age_s=60)
    stale_temp = plant_temp(reg, "upload-999999-dead.part", age_s=2 * HOUR)
    young_temp = plant_temp(reg, "upload-999999-young.part", age_s=60)

    dry = reg.live.cli("gc", "--dry-run").stdout
    assert f"would remove orphan blob {old_orphan.name}" in dry and "upload-999999-dead.part" in dry
    assert old_orphan.exists() and stale_temp.exists()

    out = reg.live.cli("gc").stdout  # default grace: an hour
    assert f"removed orphan blob {old_orphan.name}" in out
    assert not old_orphan.exists() and not stale_temp.exists()
    assert young_orphan.exists() and young_temp.exists() and kept_path.exists()
    kept_young = re.search(r"kept (\d+) blobs younger", out)
    assert kept_young and int(kept_young.group(1)) >= 1, out
    assert reg.get(f"/experts/{kept['id']}/file").content == kept_path.read_bytes()
    young_orphan.unlink()
    young_temp.unlink()


def _in_process_gc(reg: Reg, grace: float) -> GcReport:
    settings = Settings(data_dir=reg.live.data_dir, database_url=reg.live.database_url or "")
    db = Database(settings)
    try:
        return collect_garbage(db=db, store=LocalBlobStore(settings.storage_url), grace_seconds=grace)
    finally:
        db.dispose()


def test_gc_skips_temp_files_a_live_writer_holds(reg: Reg) -> None:
    held = plant_temp(reg, "upload-1-held.part", age_s=2 * HOUR)
    fd = os.open(held, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        report = _in_process_gc(reg, grace=0)
        assert held.exists()
        assert report.kept_in_flight >= 1
    finally:
        os.close(fd)
    _in_process_gc(reg, grace=0)
    assert not held.exists()


def test_gc_during_an_upload_in_flight_loses_nothing(reg: Reg) -> None:
    """An upload paused half-way while `coral gc --grace-seconds 0` runs still completes and serves its bytes."""
    path = reg.expert_file(extra_bytes=400_000)
    data = path.read_bytes()
    boundary = "gcflightboundary"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="e.safetensors"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    tail = (
        f'\r\n--{boundary}\r\nContent-Disposition: form-data; name="metadata"\r\n\r\n'
        f"{json.dumps({})}\r\n--{boundary}--\r\n"
    ).encode()
    half = len(data) // 2
    paused = threading.Event()
    resume = threading.Event()

    def body() -> Iterator[bytes]:
        yield head + data[:half]
        paused.set()
        resume.wait(60)
        yield data[half:] + tail

    result: dict[str, object] = {}

    def upload() -> None:
        r = reg.http.post(
            reg.api + "/experts",
            content=body(),
            headers={**reg.writer, "Content-Type": f"multipart/form-data; boundary={boundary}"},
        )
        result["status"] = r.status_code
        result["body"] = r.json()

    t = threading.Thread(target=upload)
    t.start()
    try:
        assert paused.wait(30)
        incoming = reg.blob_root / ".incoming"
        deadline = time.time() + 30
        while not list(incoming.glob("*.part")) and time.time() < deadline:
            time.sleep(0.05)
        in_flight = list(incoming.glob("*.part"))
        assert in_flight, "the upload's temp file should exist while it streams"
        out = reg.live.cli("gc", "--grace-seconds", "0").stdout
        assert all(p.exists() for p in in_flight), out
        assert "and 1 uploads in flight" in out, out
    finally:
        resume.set()
        t.join(60)
    assert result["status"] == 201, result
    record = result["body"]
    assert isinstance(record, dict)
    got = reg.get(f"/experts/{record['id']}/file").content
    assert hashlib.sha256(got).hexdigest() == record["sha256"] == hashlib.sha256(data).hexdigest()
    assert not list((reg.blob_root / ".incoming").glob("*.part"))
