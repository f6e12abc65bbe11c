"""Fault scenarios: a real registry stack, one fault injected per round, every answer tallied.

Shared by the fault suite (``tests/reliability/test_faults_*.py``, a few rounds each) and
``benchmarks/faults.py`` (100+ rounds each, both backends). A round injects its fault, sends
requests as a client would (raw HTTP, so every answer is seen; a retry loop that honours
``Retry-After``), lifts the fault, and times how long until a request succeeds again. At the end
the registry's data is audited (``faultkit.audit``): every acknowledged write is listed and hashes
right (else *lost*), nothing is left behind (orphan blobs, temp files, upload intents, unfinished
multipart uploads: *orphaned*), and every file a client received and used hashed to its sha256
(else *corrupt served*).

Backends: ``sqlite-local`` (the embedded default: SQLite + a blob folder) and ``postgresql-s3``
(a throwaway ``pg_ctl`` cluster + moto's S3 server behind :class:`faultkit.S3FaultProxy`).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import random
import shutil
import sqlite3
import statistics
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from tests.reliability.faultkit import (
    Cut,
    FiuRegistry,
    PgCluster,
    S3FaultProxy,
    S3Rule,
    TcpFaultProxy,
    Tmpfs,
    audit,
    is_upload_part,
    wait_for,
)
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import free_port

SQLITE_LOCAL = "sqlite-local"
POSTGRESQL_S3 = "postgresql-s3"
BACKENDS = (SQLITE_LOCAL, POSTGRESQL_S3)

#: Error codes a client may be answered while a fault lasts, and what each tells it to do.
RETRY_CODES = frozenset({"database_unavailable", "storage_unavailable", "upload_interrupted", "overloaded"})
FULL_CODES = frozenset({"insufficient_storage"})
S3_CREDS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}


# --------------------------------------------------------------------------- answers and tallies


@dataclass
class Answer:
    """One request's outcome as the client saw it."""

    kind: str  # "201", "503 database_unavailable", "reset", "timeout", ...
    status: int | None = None
    code: str | None = None
    retry_after: float | None = None
    body: Any = None
    documented: bool = True

    @property
    def ok(self) -> bool:
        return self.status is not None and 200 <= self.status < 300


def classify(resp: httpx.Response) -> Answer:
    try:
        body = resp.json()
    except ValueError:
        body = None
    code = body.get("error") if isinstance(body, dict) else None
    detail = str(body.get("detail", "")) if isinstance(body, dict) else ""
    ra = resp.headers.get("retry-after")
    retry_after = float(ra) if ra and ra.replace(".", "", 1).isdigit() else None
    status = resp.status_code
    kind = str(status) if code is None or status < 400 else f"{status} {code}"
    if status < 400:
        documented = True
    elif status == 503:
        documented = code in RETRY_CODES and retry_after is not None and bool(detail)
    elif status == 507:
        documented = code in FULL_CODES and "How to fix" in detail
    else:
        documented = code is not None and bool(detail) and status != 500
    return Answer(kind, status, code, retry_after, body, documented)


def transport_answer(exc: BaseException, *, expected: bool) -> Answer:
    if isinstance(exc, httpx.TimeoutException):
        kind = "timeout"
    elif isinstance(exc, httpx.RemoteProtocolError):
        kind = "cut"
    else:
        kind = "reset"
    return Answer(kind, documented=expected)


@dataclass
class Tally:
    fault: str
    backend: str
    rounds: int = 0
    requests: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    acked: int = 0
    lost: int = 0
    orphaned: int = 0
    corrupt_served: int = 0
    undocumented: int = 0
    undocumented_samples: list[str] = field(default_factory=list)
    recover_s: list[float] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, answer: Answer) -> Answer:
        with self._lock:
            self.requests += 1
            self.statuses[answer.kind] += 1
            if not answer.documented:
                self.undocumented += 1
                if len(self.undocumented_samples) < 5:
                    self.undocumented_samples.append(f"{answer.kind}: {json.dumps(answer.body)[:300]}")
        return answer

    def recovered(self, seconds: float | None) -> None:
        with self._lock:
            if seconds is None:
                self.notes.append("did not recover within the round's limit")
            else:
                self.recover_s.append(seconds)

    def to_dict(self) -> dict[str, Any]:
        rec = sorted(self.recover_s)
        return {
            "fault": self.fault,
            "backend": self.backend,
            "rounds": self.rounds,
            "requests": self.requests,
            "statuses": dict(sorted(self.statuses.items())),
            "acknowledged_writes": self.acked,
            "lost": self.lost,
            "orphaned": self.orphaned,
            "corrupt_served": self.corrupt_served,
            "undocumented": self.undocumented,
            "undocumented_samples": self.undocumented_samples,
            "recover_s": {
                "median": round(statistics.median(rec), 3) if rec else None,
                "p95": round(rec[max(0, math.ceil(0.95 * len(rec)) - 1)], 3) if rec else None,
                "max": round(rec[-1], 3) if rec else None,
            },
            "seconds": round(self.seconds, 1),
            "notes": self.notes[:10],
        }

    @property
    def clean(self) -> bool:
        return self.lost == 0 and self.orphaned == 0 and self.corrupt_served == 0 and self.undocumented == 0


# --------------------------------------------------------------------------- the stack


@dataclass
class Stack:
    """A running registry with its backend, tokens, a backbone, and what it needs to inject faults."""

    backend: str
    live: FiuRegistry
    admin: dict[str, str]
    writer: dict[str, str]
    backbone: str
    workdir: Path
    audit_env: dict[str, str]
    tmpfs: Tmpfs | None = None
    s3: S3FaultProxy | None = None
    pg: PgCluster | None = None
    cache_fs: Tmpfs | None = None
    acked: dict[int, str] = field(default_factory=dict)  # expert id -> sha256 of every acknowledged upload
    evaluations: dict[str, int] = field(default_factory=dict)  # job_id -> expert id of every acknowledged post
    big: set[int] = field(default_factory=set)  # experts of a few MB, for pulls
    _files: int = 0

    @property
    def fiu(self) -> FiuRegistry:
        return self.live

    def new_file(self, rng: random.Random, *, size: int | None = None) -> tuple[Path, str]:
        self._files += 1
        instruction = f"stack block {self._files} on tray {uuid.uuid4().hex[:8]}"
        path = self.workdir / "files" / f"e{self._files}.safetensors"
        path.parent.mkdir(parents=True, exist_ok=True)
        extra = size if size is not None else rng.randint(50_000, 300_000)
        make_expert_file(
            path, instruction=instruction, backbone_hash=self.backbone, seed=rng.randrange(1 << 30), extra_bytes=extra
        )
        return path, instruction

    def upload(self, path: Path, instruction: str, *, url: str | None = None, timeout: float = 60) -> Answer:
        meta = {"task_instruction": instruction, "backbone_hash": self.backbone, "alpha": 8.0}
        try:
            with open(path, "rb") as fh:
                r = httpx.post(
                    f"{url or self.live.api}/experts",
                    headers=self.writer,
                    data={"metadata": json.dumps(meta)},
                    files={"file": (path.name, fh, "application/octet-stream")},
                    timeout=timeout,
                )
        except httpx.HTTPError as exc:
            return transport_answer(exc, expected=url is not None)
        a = classify(r)
        if a.ok:
            self.acked[int(a.body["id"])] = a.body["sha256"]
        return a

    def post_eval(self, expert_id: int, job_id: str, *, timeout: float = 30) -> Answer:
        payload = {"suite": "coral-tabletop", "task": "fault", "episodes": 4, "successes": 3, "job_id": job_id}
        try:
            r = httpx.post(
                f"{self.live.api}/experts/{expert_id}/evaluations", json=payload, headers=self.writer, timeout=timeout
            )
        except httpx.HTTPError as exc:
            return transport_answer(exc, expected=False)
        a = classify(r)
        if a.ok:
            self.evaluations[job_id] = expert_id
        return a

    def download(self, expert_id: int, *, timeout: float = 60) -> tuple[Answer, bytes]:
        try:
            r = httpx.get(f"{self.live.api}/experts/{expert_id}/file", timeout=timeout)
        except httpx.HTTPError as exc:
            return transport_answer(exc, expected=False), b""
        return classify(r), r.content if r.status_code == 200 else b""

    def healthy(self) -> bool:
        return httpx.get(f"{self.live.url}/healthz", timeout=5).status_code == 200


def until_ok(tally: Tally, send: Callable[[], Answer], *, timeout: float = 60.0) -> tuple[Answer | None, float | None]:
    """Send until a 2xx, as a client that honours ``Retry-After`` would; every answer is tallied.
    Returns the last answer and the seconds it took (None if it never succeeded)."""
    t0 = time.monotonic()
    last: Answer | None = None
    while time.monotonic() - t0 < timeout:
        last = tally.add(send())
        if last.ok:
            return last, time.monotonic() - t0
        if last.status is not None and last.status < 500 and last.status not in (409, 429):
            return last, None  # a 4xx will not heal
        time.sleep(min(1.0, last.retry_after) if last.retry_after is not None else 0.1)
    return last, None


def _register(live: FiuRegistry) -> tuple[dict[str, str], dict[str, str], str]:
    admin = live.headers(live.token("admin", name="admin"))
    writer = live.headers(live.token("write", name="writer"))
    backbone = fake_backbone_hash(f"faults-{uuid.uuid4().hex[:6]}")
    r = httpx.post(f"{live.api}/backbones", json={"hash": backbone, "name": "faults"}, headers=admin, timeout=30)
    assert r.status_code in (200, 201), r.text
    return admin, writer, backbone


@contextlib.contextmanager
def stack(
    workdir: Path,
    backend: str,
    *,
    pg: PgCluster | None = None,
    moto_url: str | None = None,
    tmpfs_size: str = "96m",
    cache_tmpfs_size: str = "40m",
    env: dict[str, str] | None = None,
) -> Iterator[Stack]:
    """A registry on ``backend`` that every fault of :data:`FAULTS` can be injected into: its data dir on a
    tmpfs of ``tmpfs_size`` (on ``postgresql-s3`` that holds the upload spool), ``coral serve`` under
    ``fiu-run -x``, SQLite's busy timeout at 0.3 s (a lock held longer is a fault, not a queue), S3 behind
    :class:`S3FaultProxy`; plus a small tmpfs for a robot's cache."""
    workdir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as es:
        fs = es.enter_context(Tmpfs(workdir / "mnt", tmpfs_size))
        cache_fs = es.enter_context(Tmpfs(workdir / "cache-mnt", cache_tmpfs_size))
        data = fs.path / "data"
        extra = {
            "CORAL_LOG_LEVEL": "warning",
            "CORAL_THREADS": "16",
            "CORAL_SQLITE_BUSY_TIMEOUT_SECONDS": "0.3",
            **(env or {}),
        }
        s3 = None
        db_url = None
        if backend == POSTGRESQL_S3:
            assert pg is not None and moto_url is not None
            s3 = S3FaultProxy(moto_url)
            es.callback(s3.close)
            db_url = pg.createdb()
            bucket = f"coral-{uuid.uuid4().hex[:10]}"
            extra.update({"CORAL_STORAGE_URL": f"s3://{bucket}/faults", "CORAL_S3_ENDPOINT_URL": s3.url, **S3_CREDS})
        live = FiuRegistry(data, database_url=db_url, env=extra, log_dir=workdir)
        live.start()
        es.callback(live.stop)
        audit_env = live.env()
        if backend == POSTGRESQL_S3:
            audit_env["CORAL_S3_ENDPOINT_URL"] = str(moto_url)
        admin, writer, backbone = _register(live)
        yield Stack(backend, live, admin, writer, backbone, workdir, audit_env, fs, s3, pg, cache_fs)


@contextlib.contextmanager
def backend_stack(workdir: Path, backend: str, **kwargs: Any) -> Iterator[Stack]:
    """:func:`stack` with what ``backend`` needs started first (and stopped after): a throwaway PostgreSQL
    cluster and moto's S3 server for ``postgresql-s3``."""
    with contextlib.ExitStack() as es:
        if backend == POSTGRESQL_S3:
            pg = es.enter_context(PgCluster())
            moto = moto_server()
            es.callback(moto.stop)
            kwargs.update(pg=pg, moto_url=moto.url)
        yield es.enter_context(stack(workdir, backend, **kwargs))


def finish(st: Stack, tally: Tally, *, since: tuple[set[int], set[str]] = (set(), set())) -> Tally:
    """Audit a quiet stack: lost, corrupt and orphaned as the module docstring defines them. ``since``: the
    acknowledged uploads and posts from before this tally's rounds, not counted again."""
    # Failed uploads are undone in the background once the database answers (registry.uploads.Leftovers).
    a = audit(st.audit_env)
    deadline = time.monotonic() + 15
    while a.orphaned and time.monotonic() < deadline:
        time.sleep(1.0)
        a = audit(st.audit_env)
    tally.orphaned += a.orphaned
    if a.orphaned:
        tally.notes.append(
            f"orphans: blobs {a.orphan_blobs[:3]}, temp {a.temp_files[:3]}, intents {a.intents}, "
            f"multipart {a.multipart_uploads}"
        )
    r = httpx.get(f"{st.live.api}/experts", params={"limit": 500, "include_yanked": "true"}, timeout=30)
    listed: dict[int, str] = {}
    body = r.json()
    while True:
        listed.update({int(e["id"]): e["sha256"] for e in body["data"]})
        if not body.get("next"):
            break
        body = httpx.get(
            f"{st.live.api}/experts",
            params={"limit": 500, "include_yanked": "true", "cursor": body["next"]},
            timeout=30,
        ).json()
    bad = set(a.missing) | set(a.damaged)
    if bad:
        tally.notes.append(f"rows whose blob is missing or damaged: {sorted(bad)[:3]}")
    new_uploads = {i: sha for i, sha in st.acked.items() if i not in since[0]}
    new_posts = {j: i for j, i in st.evaluations.items() if j not in since[1]}
    for expert_id, sha in new_uploads.items():
        if listed.get(expert_id) != sha or sha in bad:
            tally.lost += 1
    for job_id, expert_id in new_posts.items():
        evals = httpx.get(f"{st.live.api}/experts/{expert_id}/evaluations", params={"limit": 500}, timeout=30).json()[
            "data"
        ]
        if sum(1 for e in evals if e.get("job_id") == job_id) != 1:
            tally.lost += 1
    tally.acked += len(new_uploads) + len(new_posts)
    if not st.healthy():
        tally.notes.append("/healthz not 200 after the rounds")
    return tally


def _check_served(st: Stack, tally: Tally, expert_id: int) -> None:
    """Download an acknowledged expert (until it succeeds) and count it corrupt if its bytes are wrong."""
    for _ in range(50):
        a, data = st.download(expert_id)
        tally.add(a)
        if a.ok:
            if hashlib.sha256(data).hexdigest() != st.acked[expert_id]:
                tally.corrupt_served += 1
            return
        time.sleep(min(1.0, a.retry_after or 0.1))
    tally.notes.append(f"expert {expert_id} could not be downloaded")


# --------------------------------------------------------------------------- storage faults


def round_disk_full(st: Stack, tally: Tally, rng: random.Random) -> None:
    """The data dir's filesystem really full: 507 with bytes needed and free; space freed: 201."""
    assert st.tmpfs is not None
    path, instruction = st.new_file(rng, size=rng.randint(300_000, 1_500_000))
    st.tmpfs.fill(leave=rng.randint(0, 128 * 1024))
    a = tally.add(st.upload(path, instruction))
    if a.status == 507:
        detail = str(a.body.get("detail", ""))
        if "needs" not in detail or "free" not in detail:
            tally.undocumented += 1
            tally.undocumented_samples.append(f"507 without needed/free: {detail[:200]}")
    eval_a = None
    if st.acked:
        eval_a = tally.add(st.post_eval(next(iter(st.acked)), f"full-{uuid.uuid4().hex}"))
    st.tmpfs.release()
    t0 = time.monotonic()
    done, took = until_ok(tally, lambda: st.upload(path, instruction))
    tally.recovered(None if took is None else time.monotonic() - t0)
    if eval_a is not None and not eval_a.ok:
        until_ok(tally, lambda: st.post_eval(next(iter(st.acked)), f"full-{uuid.uuid4().hex}"))
    if done is not None and done.ok:
        _check_served(st, tally, int(done.body["id"]))


def round_io_error(st: Stack, tally: Tally, rng: random.Random) -> None:
    """fsync (blob and, on SQLite, the database's fdatasync) fails with EIO: 503 + Retry-After; healed: 201."""
    path, instruction = st.new_file(rng)
    st.fiu.fail("fsync", errno.EIO)
    if st.backend == SQLITE_LOCAL and rng.random() < 0.5:
        st.fiu.fail("fdatasync", errno.EIO)
    try:
        tally.add(st.upload(path, instruction))
        if st.acked:
            tally.add(st.post_eval(next(iter(st.acked)), f"eio-{uuid.uuid4().hex}"))
    finally:
        st.fiu.heal()
    t0 = time.monotonic()
    done, took = until_ok(tally, lambda: st.upload(path, instruction))
    tally.recovered(None if took is None else time.monotonic() - t0)
    if done is not None and done.ok:
        _check_served(st, tally, int(done.body["id"]))


def _s3_round(st: Stack, tally: Tally, rng: random.Random, rules: list[S3Rule]) -> None:
    assert st.s3 is not None
    path, instruction = st.new_file(rng)
    st.s3.set_rules(*rules)
    t0 = time.monotonic()
    try:
        done, took = until_ok(tally, lambda: st.upload(path, instruction), timeout=90)
        if st.acked:
            _check_served(st, tally, rng.choice(list(st.acked)))
    finally:
        st.s3.clear()
    if done is None or not done.ok:
        done, took = until_ok(tally, lambda: st.upload(path, instruction))
    tally.recovered(None if took is None else time.monotonic() - t0)


def round_s3_5xx(st: Stack, tally: Tally, rng: random.Random) -> None:
    """The bucket answers 500/503 to the next k requests (k up to 12: past botocore's own retries)."""
    k = rng.randint(1, 12)
    _s3_round(st, tally, rng, [S3Rule(lambda m, t: True, "status", status=rng.choice([500, 503]), times=k)])


def round_s3_slow(st: Stack, tally: Tally, rng: random.Random) -> None:
    """The bucket answers slowly (0.2-1.5 s per request for the next few)."""
    _s3_round(
        st, tally, rng, [S3Rule(lambda m, t: True, "delay", seconds=rng.uniform(0.2, 1.5), times=rng.randint(1, 4))]
    )


def round_s3_drop_part(st: Stack, tally: Tally, rng: random.Random) -> None:
    """An UploadPart is acknowledged but lost: CompleteMultipartUpload refuses the upload."""
    _s3_round(st, tally, rng, [S3Rule(is_upload_part, "drop_part", times=rng.randint(1, 2))])


def round_s3_reset(st: Stack, tally: Tally, rng: random.Random) -> None:
    """The connection to the bucket is reset on the next k requests."""
    _s3_round(st, tally, rng, [S3Rule(lambda m, t: True, "reset", times=rng.randint(1, 8))])


# --------------------------------------------------------------------------- database faults


def _db_fault_round(
    st: Stack,
    tally: Tally,
    rng: random.Random,
    inject: Callable[[], None],
    lift: Callable[[], None],
    *,
    hold: float = 0.0,
) -> None:
    """Uploads and evaluation posts while the fault lasts (in threads), then the fault lifted: each write
    retried until acknowledged; recovery timed from the moment the fault is lifted."""
    files = [st.new_file(rng) for _ in range(2)]
    target = next(iter(st.acked)) if st.acked else None
    lifted = threading.Event()
    lifted_at: list[float] = []
    done_at: list[float] = []

    def writer(path: Path, instruction: str) -> None:
        until_ok(tally, lambda: st.upload(path, instruction), timeout=120)
        done_at.append(time.monotonic())

    def poster() -> None:
        if target is not None:
            job = f"db-{uuid.uuid4().hex}"
            until_ok(tally, lambda: st.post_eval(target, job), timeout=120)
            done_at.append(time.monotonic())

    inject()
    threads = [threading.Thread(target=writer, args=f) for f in files] + [threading.Thread(target=poster)]
    try:
        for t in threads:
            t.start()
            time.sleep(rng.uniform(0, 0.05))
        time.sleep(hold + rng.uniform(0, 0.3))
    finally:
        lift()
        lifted_at.append(time.monotonic())
        lifted.set()
    for t in threads:
        t.join(150)
    ok = [d - lifted_at[0] for d in done_at]
    tally.recovered(max(0.0, min(ok)) if ok else None)


def round_sqlite_locked(st: Stack, tally: Tally, rng: random.Random) -> None:
    """Another process holds SQLite's write lock past the busy timeout: 503; released: served at once."""
    db_file = st.live.data_dir / "coral.db"
    holder = sqlite3.connect(db_file, timeout=30, isolation_level=None)

    def lock() -> None:
        holder.execute("BEGIN EXCLUSIVE")

    def unlock() -> None:
        holder.execute("ROLLBACK")

    try:
        _db_fault_round(st, tally, rng, lock, unlock, hold=0.6)
    finally:
        holder.close()


def round_sqlite_readonly(st: Stack, tally: Tally, rng: random.Random) -> None:
    """SQLite's page writes fail with EROFS (a filesystem the kernel remounted read-only): 503; healed: 201."""
    _db_fault_round(st, tally, rng, lambda: st.fiu.fail("pwrite", errno.EROFS), st.fiu.heal, hold=0.3)


def round_sqlite_full(st: Stack, tally: Tally, rng: random.Random) -> None:
    """SQLite's page writes (the WAL) fail with ENOSPC: 507 insufficient_storage; space back: 201."""
    _db_fault_round(st, tally, rng, lambda: st.fiu.fail("pwrite", errno.ENOSPC), st.fiu.heal, hold=0.3)


def round_pg_restart(st: Stack, tally: Tally, rng: random.Random) -> None:
    """PostgreSQL restarted (fast or immediate shutdown) while uploads and posts are in flight."""
    assert st.pg is not None
    mode = rng.choice(["fast", "immediate"])
    pg = st.pg
    _db_fault_round(st, tally, rng, lambda: pg.stop(mode), pg.start, hold=0.2)


# --------------------------------------------------------------------------- network faults


def _pull_through(
    st: Stack, tally: Tally, rng: random.Random, cut: Callable[[int, int], Cut | None], *, timeout: float = 10.0
) -> None:
    """Download an acknowledged expert with the robot's client through a proxy that cuts connections."""
    from manager.client import RegistryClient

    expert_id = _big_expert(st, tally, rng)
    record = httpx.get(f"{st.live.api}/experts/{expert_id}", timeout=30).json()
    size = int(record["size_bytes"])
    with TcpFaultProxy(st.live.port, lambda n: cut(n, size)) as proxy:
        dest = st.workdir / "pulls" / uuid.uuid4().hex
        t0 = time.monotonic()
        with RegistryClient(proxy.url, timeout=timeout, retries=6, backoff=0.05, max_backoff=0.5) as client:
            try:
                result = client.download(record, dest, progress=False)
            except Exception as exc:  # counted, never used
                tally.add(Answer(f"gave up: {type(exc).__name__}", documented=hasattr(exc, "code")))
                tally.recovered(None)
                return
        for c in proxy.cuts:
            tally.add(Answer({"reset": "reset", "truncate": "cut", "stall": "timeout"}[c.action]))
        tally.add(Answer("200"))
        tally.recovered(time.monotonic() - t0)
        if hashlib.sha256(result.path.read_bytes()).hexdigest() != st.acked[expert_id]:
            tally.corrupt_served += 1


def round_net_reset(st: Stack, tally: Tally, rng: random.Random) -> None:
    """The connection is reset (RST) mid-body, on the first one or two connections of a pull."""
    n_cuts = rng.randint(1, 2)
    _pull_through(st, tally, rng, lambda n, size: Cut("reset", rng.randint(0, size)) if n <= n_cuts else None)


def round_net_truncate(st: Stack, tally: Tally, rng: random.Random) -> None:
    """A proxy closes the connection cleanly mid-body (fewer bytes than Content-Length)."""
    _pull_through(st, tally, rng, lambda n, size: Cut("truncate", rng.randint(0, size)) if n == 1 else None)


def round_net_stall(st: Stack, tally: Tally, rng: random.Random) -> None:
    """The body stalls for longer than the client's read timeout (1 s) mid-transfer."""
    _pull_through(
        st, tally, rng, lambda n, size: Cut("stall", rng.randint(0, size), seconds=2.0) if n == 1 else None, timeout=1.0
    )


def round_eval_reset(st: Stack, tally: Tally, rng: random.Random) -> None:
    """An evaluation post reaches the registry but its answer is cut: the client's retry must not duplicate it."""
    from manager.client import RegistryClient

    if not st.acked:
        done, _ = until_ok(tally, lambda: st.upload(*st.new_file(rng)))
        assert done is not None and done.ok
    expert_id = rng.choice(list(st.acked))
    job = f"reset-{uuid.uuid4().hex}"
    # After the request went up, before (or while) the answer comes down.
    with TcpFaultProxy(st.live.port, lambda n: Cut("reset", rng.randint(0, 40)) if n == 1 else None) as proxy:
        token = st.writer["Authorization"].split()[1]
        t0 = time.monotonic()
        with RegistryClient(proxy.url, token, timeout=10, retries=6, backoff=0.05, max_backoff=0.5) as client:
            body = client.post_evaluation(
                expert_id, {"suite": "coral-tabletop", "task": "fault", "episodes": 4, "successes": 1, "job_id": job}
            )
        for _ in proxy.cuts:
            tally.add(Answer("reset"))
        tally.add(Answer("200/201"))
        tally.recovered(time.monotonic() - t0)
    assert body["job_id"] == job
    st.evaluations[job] = expert_id


def round_upload_reset(st: Stack, tally: Tally, rng: random.Random) -> None:
    """An upload's body is cut (RST) on its way up: nothing is left behind; the retry is stored once."""
    path, instruction = st.new_file(rng)
    size = path.stat().st_size
    with TcpFaultProxy(
        st.live.port, lambda n: Cut("reset", rng.randint(0, size), direction="up") if n == 1 else None
    ) as proxy:
        t0 = time.monotonic()
        done, took = until_ok(tally, lambda: st.upload(path, instruction, url=f"{proxy.url}/api/v1"))
    tally.recovered(None if took is None else time.monotonic() - t0)
    if done is not None and done.ok:
        _check_served(st, tally, int(done.body["id"]))


# --------------------------------------------------------------------------- the robot's cache


def round_cache_disk_full(st: Stack, tally: Tally, rng: random.Random) -> None:
    """The robot's cache disk fills up mid-download: InsufficientDiskSpaceError, the partial kept (a prefix
    of the right bytes) and never served, the index consistent; with space back the pull resumes."""
    from manager.cache import ExpertCache
    from manager.client import RegistryClient
    from manager.errors import InsufficientDiskSpaceError

    cache_fs = st.cache_fs
    assert cache_fs is not None
    expert_id = _big_expert(st, tally, rng)
    record = httpx.get(f"{st.live.api}/experts/{expert_id}", timeout=30).json()
    size, sha = int(record["size_bytes"]), record["sha256"]
    root = cache_fs.path / f"cache-{uuid.uuid4().hex[:6]}"
    cache = ExpertCache(root, budget=10 * size)
    failure: list[BaseException] = []
    rate = max(1, size // 2)  # ~2 s per download: time to fill the disk in the middle

    def fetch() -> None:
        with RegistryClient(st.live.url, retries=2, backoff=0.05) as client:
            try:
                cache.fetch(record, client, progress=False, rate_limit=rate)
            except BaseException as exc:
                failure.append(exc)

    worker = threading.Thread(target=fetch)
    worker.start()
    partial = cache.partial_path(sha)
    wait_for(
        lambda: partial.exists() and partial.stat().st_size >= rng.uniform(0.1, 0.7) * size, timeout=20, interval=0.02
    )
    cache_fs.fill()
    worker.join(60)
    tally.requests += 1
    if not failure:
        tally.statuses["fit"] += 1  # finished before the disk filled
    elif isinstance(failure[0], InsufficientDiskSpaceError):
        tally.statuses["insufficient_disk_space"] += 1
    else:
        tally.statuses[f"error {type(failure[0]).__name__}"] += 1
        tally.undocumented += 1
        tally.undocumented_samples.append(str(failure[0])[:300])
    # Never served: not listed, verify clean, the kept partial a prefix of the right bytes.
    expected = None
    if cache.path_for(sha, touch=False) is not None and failure:
        tally.corrupt_served += 1
    report = cache.verify()
    if report.corrupt or report.missing:
        tally.corrupt_served += 1
    if partial.exists():
        expected = expected or _expert_bytes(st, expert_id)
        kept = partial.read_bytes()
        if expected[: len(kept)] != kept:
            tally.corrupt_served += 1
            tally.notes.append("the kept partial is not a prefix of the expert")
    cache_fs.release()
    t0 = time.monotonic()
    with RegistryClient(st.live.url, retries=4, backoff=0.05) as client:
        res = cache.fetch(record, client, progress=False)
    tally.recovered(time.monotonic() - t0)
    tally.add(Answer("resumed" if res.resumed_from else ("cached" if res.cache_hit else "fetched from 0")))
    tally.acked += 1
    if hashlib.sha256(res.path.read_bytes()).hexdigest() != sha:
        tally.corrupt_served += 1
    if cache.path_for(sha, touch=False) is None:
        tally.lost += 1
    if cache.usage().reserved_bytes:
        tally.orphaned += 1
        tally.notes.append("a reservation outlived its download")
    cache.close()
    shutil.rmtree(root, ignore_errors=True)


def _big_expert(st: Stack, tally: Tally, rng: random.Random) -> int:
    """An acknowledged expert of about 3 MB for the pulls (uploaded once per stack)."""
    for expert_id in st.acked:
        if expert_id in st.big:
            return expert_id
    done, _ = until_ok(tally, lambda: st.upload(*st.new_file(rng, size=3_000_000)))
    assert done is not None and done.ok, done
    st.big.add(int(done.body["id"]))
    return int(done.body["id"])


def _expert_bytes(st: Stack, expert_id: int) -> bytes:
    r = httpx.get(f"{st.live.api}/experts/{expert_id}/file", timeout=60)
    r.raise_for_status()
    return r.content


# --------------------------------------------------------------------------- catalogue


@dataclass(frozen=True)
class Fault:
    name: str
    backends: tuple[str, ...]
    run: Callable[[Stack, Tally, random.Random], None]
    what: str = ""


FAULTS: dict[str, Fault] = {
    f.name: f
    for f in [
        Fault("disk_full", BACKENDS, round_disk_full, "the data dir's disk really full (tmpfs)"),
        Fault("io_error", BACKENDS, round_io_error, "fsync (and SQLite's fdatasync) fail with EIO (libfiu)"),
        Fault("s3_5xx", (POSTGRESQL_S3,), round_s3_5xx, "the bucket answers 500/503 to the next 1-12 requests"),
        Fault("s3_slow", (POSTGRESQL_S3,), round_s3_slow, "the bucket answers 0.2-1.5 s late"),
        Fault(
            "s3_drop_part",
            (POSTGRESQL_S3,),
            round_s3_drop_part,
            "the bucket acknowledges a multipart part and loses it",
        ),
        Fault("s3_reset", (POSTGRESQL_S3,), round_s3_reset, "connections to the bucket reset"),
        Fault(
            "db_restart",
            (POSTGRESQL_S3,),
            round_pg_restart,
            "PostgreSQL stopped (fast/immediate) and started mid-request",
        ),
        Fault("db_locked", (SQLITE_LOCAL,), round_sqlite_locked, "SQLite's write lock held past busy_timeout"),
        Fault("db_readonly", (SQLITE_LOCAL,), round_sqlite_readonly, "SQLite's writes fail with EROFS (libfiu)"),
        Fault("db_full", (SQLITE_LOCAL,), round_sqlite_full, "SQLite's WAL writes fail with ENOSPC (libfiu)"),
        Fault("net_reset", BACKENDS, round_net_reset, "a pull's connection reset mid-body (proxy)"),
        Fault("net_truncate", BACKENDS, round_net_truncate, "a pull truncated by a proxy (clean close)"),
        Fault("net_stall", BACKENDS, round_net_stall, "a pull stalls past the client's read timeout"),
        Fault(
            "eval_reset", BACKENDS, round_eval_reset, "an evaluation post's answer reset after it reached the registry"
        ),
        Fault("upload_reset", BACKENDS, round_upload_reset, "an upload's body reset on its way up"),
        Fault("cache_disk_full", (SQLITE_LOCAL,), round_cache_disk_full, "the robot's cache disk fills mid-download"),
    ]
}


def run_rounds(st: Stack, fault: Fault, rounds: int, *, seed: int = 0) -> Tally:
    """``rounds`` rounds of ``fault`` on ``st``, then the audit; the tally."""
    rng = random.Random(f"{fault.name}-{st.backend}-{seed}")
    tally = Tally(fault.name, st.backend)
    t0 = time.monotonic()
    since = (set(st.acked), set(st.evaluations))
    if not st.acked:
        done, _ = until_ok(tally, lambda: st.upload(*st.new_file(rng)))  # something to post evaluations to
        assert done is not None and done.ok, done
    for _ in range(rounds):
        fault.run(st, tally, rng)
        tally.rounds += 1
    finish(st, tally, since=since)
    tally.seconds = time.monotonic() - t0
    return tally


def moto_server() -> Any:
    """moto's S3 server on a loopback port (a real HTTP endpoint); ``.stop()`` when done."""
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    server.url = f"http://127.0.0.1:{port}"  # type: ignore[attr-defined]
    return server


__all__ = [
    "BACKENDS",
    "FAULTS",
    "POSTGRESQL_S3",
    "SQLITE_LOCAL",
    "Fault",
    "Stack",
    "Tally",
    "backend_stack",
    "moto_server",
    "run_rounds",
    "stack",
]
