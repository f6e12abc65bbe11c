"""Upload intents keep ``coral gc`` with no grace period, run on another host, off every upload's blob.

Real parts throughout: real uploads (a slow client against a running ``coral serve``, and
``registry.uploads.ingest`` in process where the test must stop an upload between storing its
blob and committing its row), real databases (SQLite and the local PostgreSQL), the local store
and moto's S3 server on loopback. "Another host" is a second data dir: its own S3 spool and its own
store lock, sharing only the database and the storage, as a second replica does.

Each protected case has a control that removes the upload's intent first: then gc does delete
the blob (or abort the multipart upload) and the upload fails cleanly with no row, so the tests
show the intent is what keeps the blob, not luck or a lock.
"""

from __future__ import annotations

import hashlib
import json
import re
import socket
import tarfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import delete, func, select

from registry import intents, migrate
from registry.db import Database
from registry.errors import UploadInterruptedError
from registry.gc import collect_garbage, delete_blob_if_unused
from registry.models import Backbone, Expert, UploadIntent
from registry.settings import Settings
from registry.store import BlobStore, open_store
from registry.uploads import ingest
from tests.registry.conftest import S3_CREDS, Reg, unique_task
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import (
    CORAL,
    REPO,
    LiveRegistry,
    TempPostgresDatabase,
    base_env,
    postgres_available,
)

BUCKET = "coral-intents"
HOUR = 3600


# =========================================================================== fixtures


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def fresh_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """An empty database on each backend, migrated to head."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'catalog.db'}"
        migrate.upgrade(url)
        yield url
        return
    if not postgres_available():
        pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL (start it: scripts/services.sh)")
    with TempPostgresDatabase() as url:
        migrate.upgrade(url)
        yield url


def _settings(data_dir: Path, url: str, storage: str, endpoint: str | None, **extra: Any) -> Settings:
    kw: dict[str, Any] = {"data_dir": data_dir, "database_url": url, **extra}
    if storage == "s3":
        assert endpoint
        kw.update(
            storage_url=f"s3://{BUCKET}/{data_dir.parent.name[-20:]}",
            s3_endpoint_url=endpoint,
            s3_region="us-east-1",
            s3_access_key_id="testing",
            s3_secret_access_key="testing",
            s3_part_bytes=5 << 20,
        )
    else:
        kw.update(storage_url=str(data_dir.parent / "shared-blobs"))  # one folder both "hosts" mount
    return Settings(**kw)


def _reg_url(reg: Reg) -> str:
    return reg.live.database_url or f"sqlite:///{reg.live.data_dir / 'coral.db'}"


@contextmanager
def _db(url: str, data_dir: Path) -> Iterator[Database]:
    db = Database(Settings(data_dir=data_dir, database_url=url))
    try:
        yield db
    finally:
        db.dispose()


def _gc_here(reg: Reg) -> Any:
    return _gc_elsewhere(Settings(data_dir=reg.live.data_dir, database_url=_reg_url(reg)))


def _intents(db: Database) -> list[UploadIntent]:
    with db.read() as session:
        return list(session.scalars(select(UploadIntent)))


def _gc_elsewhere(settings: Settings) -> Any:
    """`coral gc --grace-seconds 0` as another host runs it: its own store object, spool and lock."""
    db = Database(settings)
    try:
        return collect_garbage(db=db, store=open_store(settings), grace_seconds=0)
    finally:
        db.dispose()


# =========================================================================== in the window: blob stored, row not yet
class _HookedStore:
    """The host's real store, with a callback at one moment of ``commit`` (to run gc exactly there)."""

    def __init__(self, inner: BlobStore, after_put: Callable[[], None] | None) -> None:
        self._inner = inner
        self._after_put = after_put

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def commit(self, writer: Any) -> bool:
        created = self._inner.commit(writer)
        if self._after_put:
            self._after_put()
        return created


class _PausingS3Client:
    """boto3's client, running a callback when every part is sent but the multipart upload is not completed."""

    def __init__(self, inner: Any, before_complete: Callable[[], None]) -> None:
        self._inner = inner
        self._before_complete = before_complete

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def complete_multipart_upload(self, **kw: Any) -> Any:
        self._before_complete()
        return self._inner.complete_multipart_upload(**kw)


MOMENTS = [("local", "after_put"), ("s3", "after_put"), ("s3", "during_multipart")]


@pytest.mark.parametrize("protected", [True, False], ids=["intent", "control-no-intent"])
@pytest.mark.parametrize(("storage", "moment"), MOMENTS, ids=[f"{s}-{m}" for s, m in MOMENTS])
def test_gc_elsewhere_between_store_and_row(
    storage: str, moment: str, protected: bool, fresh_url: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    endpoint = request.getfixturevalue("s3_endpoint") if storage == "s3" else None
    host_a = _settings(tmp_path / "host-a", fresh_url, storage, endpoint)
    host_b = _settings(tmp_path / "host-b", fresh_url, storage, endpoint)
    db = Database(host_a)
    try:
        backbone = fake_backbone_hash(f"intents-{uuid.uuid4().hex}")
        with db.write() as session:
            session.add(Backbone(hash=backbone, name="bb"))
        path = make_expert_file(
            tmp_path / "e.safetensors", instruction=unique_task(), backbone_hash=backbone, extra_bytes=300_000
        )
        data = path.read_bytes()
        sha = hashlib.sha256(data).hexdigest()
        store = open_store(host_a)
        reports: list[Any] = []

        def gc_now() -> None:
            assert store.stat(sha) is not None or moment == "during_multipart"
            if not protected:  # the control: as if uploads recorded nothing
                with db.write() as session:
                    session.execute(delete(UploadIntent))
            reports.append(_gc_elsewhere(host_b))

        if moment == "during_multipart":
            store.client = _PausingS3Client(store.client, gc_now)  # type: ignore[attr-defined]
            hooked = _HookedStore(store, None)
        else:
            hooked = _HookedStore(store, gc_now)
        writer = store.new_upload()
        writer.write(data)
        writer.finish()
        intent_id = intents.begin(db, ttl_seconds=HOUR)

        def upload() -> Any:
            return ingest(
                db=db,
                store=hooked,
                settings=host_a,
                writer=writer,
                declared_raw=None,  # type: ignore[arg-type]
                uploader="t",
                intent_id=intent_id,
            )

        if protected:
            result = upload()
            assert result.created and result.expert.sha256 == sha
            (report,) = reports
            assert report.orphan_blobs == [] and report.temp_files == []
            if moment == "during_multipart":
                assert report.kept_in_flight >= 1  # the multipart upload, however old, is kept
            else:
                assert report.kept_intent == 1 and report.live_intents == 1
            assert store.stat(sha) is not None
            assert b"".join(store.read(sha)) == data
            assert _intents(db) == []  # deleted with the row
            again = _gc_elsewhere(host_b)  # and now the row keeps it
            assert again.orphan_blobs == [] and store.stat(sha) is not None
        else:
            # gc took the blob (or aborted the multipart upload): the upload must fail and catalog nothing.
            with pytest.raises(UploadInterruptedError):  # a 503: retry
                upload()
            if moment == "during_multipart":
                assert reports[0].temp_files and reports[0].temp_files[0].startswith("s3-multipart:")
            else:
                assert reports[0].orphan_blobs == [sha]
            assert store.stat(sha) is None
            with db.read() as session:
                assert session.scalar(select(func.count()).select_from(Expert)) == 0
            assert _intents(db) == []
    finally:
        db.dispose()


def test_deletion_waits_for_the_blob_lock_and_sees_what_was_committed(fresh_url: str, tmp_path: Path) -> None:
    """delete_blob_if_unused blocks while another transaction holds the blob's lock, then sees its commit."""
    settings = _settings(tmp_path / "host", fresh_url, "local", None)
    db = Database(settings)
    try:
        store = open_store(settings)
        writer = store.new_upload()
        writer.write(b"locked bytes " + uuid.uuid4().bytes)
        sha = writer.finish()
        store.commit(writer)
        holding, release = threading.Event(), threading.Event()

        def uploader() -> None:  # an upload's U3: names the sha256 under the lock, commits late
            with db.write() as session:
                intents.lock_blob(session, sha)
                session.add(
                    UploadIntent(
                        id=uuid.uuid4().hex,
                        sha256=sha,
                        host="h",
                        pid=1,
                        expires_at=datetime.now(timezone.utc) + timedelta(hours=1),
                    )
                )
                session.flush()
                holding.set()
                release.wait(30)

        result: list[bool] = []
        up = threading.Thread(target=uploader)
        up.start()
        assert holding.wait(30)
        gc = threading.Thread(target=lambda: result.append(delete_blob_if_unused(db=db, store=store, sha256=sha)))
        gc.start()
        gc.join(1.0)
        assert gc.is_alive() and result == [], "the deletion must wait for the lock"
        release.set()
        up.join(30)
        gc.join(30)
        assert result == [False] and store.stat(sha) is not None
        with db.write() as session:
            session.execute(delete(UploadIntent))
        assert delete_blob_if_unused(db=db, store=store, sha256=sha) is True
        assert store.stat(sha) is None
    finally:
        db.dispose()


# =========================================================================== a slow client against a running server
@contextmanager
def _paused_upload(url: str, headers: dict[str, str], data: bytes) -> Iterator[dict[str, Any]]:
    """Stream an upload, stop half-way until the block ends, then finish it; the result lands in the dict."""
    boundary = f"intents{uuid.uuid4().hex}"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="e.safetensors"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    tail = f"\r\n--{boundary}--\r\n".encode()
    half = len(data) // 2
    paused, resume = threading.Event(), threading.Event()
    result: dict[str, Any] = {}

    def body() -> Iterator[bytes]:
        yield head + data[:half]
        paused.set()
        resume.wait(60)
        yield data[half:] + tail

    def run() -> None:
        try:
            r = httpx.post(
                url,
                content=body(),
                headers={**headers, "Content-Type": f"multipart/form-data; boundary={boundary}"},
                timeout=60,
            )
            result["status"], result["body"] = r.status_code, r.json()
        except httpx.HTTPError as exc:
            result["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    try:
        assert paused.wait(30)
        time.sleep(0.2)  # the first half reaches the server's temp file
        yield result
    finally:
        resume.set()
        t.join(60)


def _wait_for(check: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + 30
    while not check():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_upload_streaming_through_gc_on_local_store(reg: Reg) -> None:
    data = reg.expert_file(extra_bytes=400_000).read_bytes()
    with _db(_reg_url(reg), reg.workdir) as db, _paused_upload(reg.api + "/experts", reg.writer, data) as result:
        _wait_for(lambda: any(i.pid == reg.live.proc.pid for i in _intents(db)), "the upload's intent")  # type: ignore[union-attr]
        (mine,) = [i for i in _intents(db) if reg.live.proc and i.pid == reg.live.proc.pid]
        assert mine.sha256 is None and mine.host == socket.gethostname()  # recorded before the first byte
        out = reg.live.cli("gc", "--grace-seconds", "0").stdout
        live = re.search(r"the (\d+) live ones", out)
        assert live and int(live.group(1)) >= 1, out
        intent_id = mine.id
    assert result.get("status") == 201, result
    record = result["body"]
    assert reg.get(f"/experts/{record['id']}/file").content == data
    with _db(_reg_url(reg), reg.workdir) as db:
        assert intent_id not in {i.id for i in _intents(db)}


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def s3_replicas(request: pytest.FixtureRequest, s3_endpoint: str, tmp_path: Path) -> Iterator[dict[str, Any]]:
    """A registry on S3 (host A) and the settings of another host (B) sharing its database and bucket."""
    prefix = f"replicas-{uuid.uuid4().hex[:8]}"
    with ExitStack() as stack:
        url: str | None = None
        if request.param == "postgres":
            if not postgres_available():
                pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL (start it: scripts/services.sh)")
            url = stack.enter_context(TempPostgresDatabase())
        env = {"CORAL_STORAGE_URL": f"s3://{BUCKET}/{prefix}", "AWS_ENDPOINT_URL": s3_endpoint, **S3_CREDS}
        live = stack.enter_context(LiveRegistry(tmp_path / "host-a", database_url=url, env=env))
        admin = live.headers(live.token("admin"))
        backbone = fake_backbone_hash(f"s3-replicas-{uuid.uuid4().hex}")
        r = httpx.post(f"{live.api}/backbones", json={"hash": backbone, "name": "bb"}, headers=admin, timeout=30)
        assert r.status_code == 201, r.text
        gc_env = base_env(
            **env,
            CORAL_DATA_DIR=str(tmp_path / "host-b"),
            CORAL_DATABASE_URL=url or f"sqlite:///{live.data_dir / 'coral.db'}",
        )
        yield {
            "live": live,
            "admin": admin,
            "backbone": backbone,
            "prefix": prefix,
            "gc_env": gc_env,
            "endpoint": s3_endpoint,
        }


def test_upload_streaming_through_gc_on_another_host_s3(s3_replicas: dict[str, Any], tmp_path: Path) -> None:
    """The same bytes were an old orphan in the bucket: gc on host B deletes it mid-stream, the upload stores
    them again."""
    import boto3

    ctx = s3_replicas
    s3 = boto3.client(
        "s3",
        endpoint_url=ctx["endpoint"],
        region_name="us-east-1",
        aws_access_key_id="testing",
        aws_secret_access_key="testing",
    )
    path = make_expert_file(
        tmp_path / "e.safetensors", instruction=unique_task(), backbone_hash=ctx["backbone"], extra_bytes=400_000
    )
    data = path.read_bytes()
    sha = hashlib.sha256(data).hexdigest()
    key = f"{ctx['prefix']}/{sha[:2]}/{sha[2:4]}/{sha}"
    s3.put_object(Bucket=BUCKET, Key=key, Body=data)  # an orphan of these bytes (a purged expert's)
    time.sleep(1.1)  # S3 times have one-second resolution; grace 0 must see it as old
    with _paused_upload(ctx["live"].api + "/experts", ctx["admin"], data) as result:
        gc = subprocess_gc(ctx["gc_env"])
        assert "removed 1 orphan blobs" in gc, gc
        live = re.search(r"the (\d+) live ones", gc)
        assert live and int(live.group(1)) == 1, gc  # host A's upload, seen from host B
    assert result.get("status") == 201, result
    assert s3.get_object(Bucket=BUCKET, Key=key)["Body"].read() == data
    got = httpx.get(f"{ctx['live'].api}/experts/{result['body']['id']}/file", timeout=30)
    assert got.status_code == 200 and got.content == data
    env = ctx["gc_env"]
    after = _gc_elsewhere(
        Settings(
            data_dir=Path(env["CORAL_DATA_DIR"]),
            database_url=env["CORAL_DATABASE_URL"],
            storage_url=env["CORAL_STORAGE_URL"],
            s3_endpoint_url=ctx["endpoint"],
            s3_access_key_id="testing",
            s3_secret_access_key="testing",
        )
    )
    assert after.orphan_blobs == [] and after.live_intents == 0 and after.stale_intents == []


def subprocess_gc(env: dict[str, str]) -> str:
    import subprocess

    res = subprocess.run(
        [*CORAL, "gc", "--grace-seconds", "0"], env=env, cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


# =========================================================================== stale intents
def test_killed_replica_leaves_a_stale_intent_that_gc_removes(reg: Reg, tmp_path: Path) -> None:
    """Replica B (same database and blob folder, 1 s intent TTL) is SIGKILLed mid-upload; gc reports and
    removes its intent."""
    url = _reg_url(reg)
    env = {"CORAL_STORAGE_URL": str(reg.blob_root), "CORAL_UPLOAD_INTENT_TTL_SECONDS": "1"}
    replica = LiveRegistry(tmp_path / "replica-b", database_url=url, env=env).start()
    try:
        assert replica.proc is not None
        pid = replica.proc.pid
        data = reg.expert_file(extra_bytes=300_000).read_bytes()
        with _db(url, tmp_path) as db, _paused_upload(replica.api + "/experts", reg.writer, data):
            _wait_for(lambda: any(i.pid == pid for i in _intents(db)), "the replica's intent")
            replica.kill()
    finally:
        replica.kill()
    with _db(url, tmp_path) as db:
        (left,) = [i for i in _intents(db) if i.pid == pid]
        _wait_for(lambda: left.expires_at < datetime.now(timezone.utc), "the intent to expire")
        out = reg.live.cli("gc", "--grace-seconds", "0").stdout
        assert (
            f"removed stale upload intent {left.id} for (still streaming, no sha256 yet) "
            f"by {socket.gethostname()} pid {pid}" in out
        ), out
        assert f"stale upload upload-{pid}-" in out, out  # its temp file too: the kernel dropped the writer's lock
        assert left.id not in {i.id for i in _intents(db)}


def _plant_orphan(reg: Reg, content: bytes) -> str:
    sha = hashlib.sha256(content).hexdigest()
    path = reg.blob_root / sha[:2] / sha[2:4] / sha
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    return sha


def test_stale_intent_stops_protecting_live_one_keeps(reg: Reg) -> None:
    stale_sha = _plant_orphan(reg, b"stale " + uuid.uuid4().bytes)
    live_sha = _plant_orphan(reg, b"live " + uuid.uuid4().bytes)
    time.sleep(0.05)
    url = _reg_url(reg)
    with _db(url, reg.workdir) as db:
        stale_id = intents.begin(db, ttl_seconds=HOUR)
        intents.bind(db, stale_id, stale_sha, ttl_seconds=-60)  # its uploader died a minute past its TTL
        live_id = intents.begin(db, ttl_seconds=HOUR)
        intents.bind(db, live_id, live_sha, ttl_seconds=HOUR)
        try:
            dry = reg.live.cli("gc", "--grace-seconds", "0", "--dry-run").stdout
            assert f"would remove stale upload intent {stale_id} for {stale_sha}" in dry, dry
            assert f"would remove orphan blob {stale_sha}" in dry and live_sha not in dry, dry
            assert {i.id for i in _intents(db)} >= {stale_id, live_id}
            out = reg.live.cli("gc", "--grace-seconds", "0").stdout
            assert f"removed stale upload intent {stale_id}" in out and f"removed orphan blob {stale_sha}" in out, out
            assert live_sha not in out and re.search(r"kept [1-9]\d* blobs named by", out), out
            assert not (reg.blob_root / stale_sha[:2] / stale_sha[2:4] / stale_sha).exists()
            assert (reg.blob_root / live_sha[:2] / live_sha[2:4] / live_sha).exists()
            assert stale_id not in {i.id for i in _intents(db)}
        finally:
            intents.drop(db, live_id)
    assert live_sha in _gc_here(reg).orphan_blobs  # no intent, no row: an ordinary orphan now


# =========================================================================== purge, fsck, backup
def test_purge_keeps_a_blob_an_upload_elsewhere_is_committing(reg: Reg) -> None:
    record = reg.upload_ok(reg.expert_file(extra_bytes=50_000))
    sha = record["sha256"]
    blob = reg.blob_root / sha[:2] / sha[2:4] / sha
    with _db(_reg_url(reg), reg.workdir) as db:
        other = intents.begin(db, ttl_seconds=HOUR)  # another replica, between storing these bytes and its row
        intents.bind(db, other, sha, ttl_seconds=HOUR)
        try:
            r = reg.http.delete(f"{reg.api}/experts/{record['id']}", params={"purge": "true"}, headers=reg.admin)
            assert r.status_code == 200, r.text
            assert blob.exists(), "purge deleted a blob an upload in flight names"
        finally:
            intents.drop(db, other)
    assert sha in _gc_here(reg).orphan_blobs
    assert not blob.exists()


def test_fsck_and_backup_do_not_treat_intents_as_catalog(reg: Reg, tmp_path: Path) -> None:
    sha = _plant_orphan(reg, b"being committed " + uuid.uuid4().bytes)
    with _db(_reg_url(reg), reg.workdir) as db:
        intent_id = intents.begin(db, ttl_seconds=HOUR)
        intents.bind(db, intent_id, sha, ttl_seconds=HOUR)
        try:
            fsck = reg.live.cli("fsck", check=False)
            assert f"IN FLIGHT {sha}" in fsck.stdout and f"ORPHAN   {sha}" not in fsck.stdout, fsck.stdout
            archive = tmp_path / "backup.tar"
            reg.live.cli("backup", str(archive))
            with tarfile.open(archive) as tar:
                catalog = json.loads(tar.extractfile("catalog.json").read())  # type: ignore[union-attr]
            assert "upload_intents" not in catalog["tables"] and "experts" in catalog["tables"]
        finally:
            intents.drop(db, intent_id)
    restored = tmp_path / "restored"
    res = _run_coral("restore", str(archive), "--data-dir", str(restored))
    assert res.returncode == 0, res.stdout + res.stderr
    with _db(f"sqlite:///{restored / 'coral.db'}", restored) as db:
        assert _intents(db) == []
        with db.read() as session:
            assert session.scalar(select(func.count()).select_from(Expert)) == len(catalog["tables"]["experts"])
    (reg.blob_root / sha[:2] / sha[2:4] / sha).unlink()


def _run_coral(*args: str) -> Any:
    import subprocess

    return subprocess.run([*CORAL, *args], env=base_env(), cwd=REPO, capture_output=True, text=True, timeout=180)
