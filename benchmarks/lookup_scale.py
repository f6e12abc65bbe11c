"""Lookups at scale: ``GET /experts`` on 100,000 experts, SQLite and PostgreSQL, 64 concurrent clients.

**The catalog.** 100,000 experts made by the registry's own code: the schema is
the one ``registry.migrate`` (= ``coral db upgrade``) creates, backbones are
registered with ``crud.create_backbone``, every expert row (and its tag rows) is
inserted by ``crud.create_expert`` — the function the upload path
(``registry.uploads.ingest``) calls — from the metadata a validated upload would
carry (rank, sorted target modules, dtype, tags, default name), evaluations by
``crud.create_evaluation`` (which keeps ``experts.success_rate`` in step), yanks
by ``crud.yank_expert``; in transactions of 2,000 uploads instead of one each,
because 100,000 HTTP uploads on 2 cores take far longer than the lookups they
would let us measure. **No blob files exist**: ``sha256`` and ``size_bytes`` are
made up (sizes as a LoRA of that rank on that backbone would have), so downloads
and ``coral fsck`` would fail; lookups never open a blob. Contents: the 40 LIBERO
task instructions (``sim_eval/data/libero_tasks.json``) x scene variants, on four
backbones of unequal popularity, 1 to 12 versions per (task, backbone), tags
(the LIBERO suite, ``r<rank>``, ``sim``/``real``, some ``curated``/``nightly``),
about 30% evaluated once or twice, 3% yanked.

The catalog is seeded once into a SQLite file under ``--cache-dir`` and reused
(a rerun copies it and migrates the copy to head, so a new migration is tested
on the cached catalog too). PostgreSQL gets a fresh database
(``TempPostgresDatabase``), migrated to head, then the same rows copied table by
table from the SQLite catalog (sequences moved past the ids), then ``VACUUM
ANALYZE`` — what autovacuum does within a minute of a bulk load; SQLite gets no
``ANALYZE`` (the registry never runs it, so its plans are the ones a deployment has).

**The server.** A real ``coral serve --workers 2`` (``tests.support.server.LiveRegistry``)
on loopback, default pool settings, warning-level logs.

**The load.** ``--clients`` keep-alive HTTP/1.1 connections, spread over
``--client-procs`` processes running a minimal asyncio client (~0.1 ms of CPU per
request, measured, a fraction of httpx's), so the 2 cores go to the server. The
connections are opened spread out over half a second: a burst of connects is accepted
by whichever uvicorn worker wakes first, which would then serve most of the load
alone; the split per worker is recorded. Per kind:

* ``healthz``   ``GET /healthz`` (HTTP + framework + ``SELECT 1``): the baseline floor;
* ``exact``     ``GET /api/v1/experts?instruction=<task, retyped>&backbone_hash=H&sort=-version&limit=500``,
                what ``manager.client.RegistryClient.find`` sends (the exact-instruction resolution);
* ``filtered``  ``GET /api/v1/experts?backbone_hash=H&tag=T&sort=S&limit=L`` with S in
                ``-created_at, -success_rate, name`` and L in 20, 50 (first pages: they carry the total ``count``);
* ``cursor``    ``GET /api/v1/experts?backbone_hash=H&limit=100&cursor=C``: keyset pages deep inside a
                backbone's catalog (the walk ``coral-pull sync`` and the resolver's catalog fetch do).

Each kind runs for ``--seconds`` in **closed loop** (every client sends its next
request when the last answer arrived: throughput at saturation, and latency that is
mostly queueing, ≈ clients / rps), then **paced** once per ``--paced-fraction`` (open
loop: the clients together offer that share of the kind's closed-loop rate on a fixed
schedule; a request's latency counts from its scheduled send time, so a stall is not
hidden by the client waiting). On a shared machine ``--repeats N`` runs each phase N
times and reports the worst p99 among the runs during which other processes used
under 10% of the CPU (else the least disturbed run, flagged ``disturbed``); all are
recorded. Every answer's status is checked, every 10th body too (counts
and rows against the catalog). Measured alongside: the client processes' own CPU,
the server's (all uvicorn processes) and PostgreSQL's, the whole machine's busy
share and load average, so the client's share is reported, not assumed.

``--explain`` prints and records the query plans (``EXPLAIN QUERY PLAN`` on SQLite,
``EXPLAIN ANALYZE`` on PostgreSQL) of each kind's SQL, captured from ``crud.list_experts``
itself, and its in-process database time.

    .venv/bin/python benchmarks/lookup_scale.py [--experts 100000] [--clients 64] [--seconds 10]
        [--backends sqlite,postgresql] [--workers 2] [--paced-fraction 0.5,0.25] [--repeats 1]
        [--cache-dir DIR] [--explain | --explain-only] [--quick]

``--quick`` is the smoke size (``--experts 2000 --seconds 2``). Results:
``benchmarks/results/lookup_scale.json`` (``--out``; a ``--quick`` run writes to the
temp folder unless ``--out`` is given).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import json
import multiprocessing as mp
import os
import platform
import random
import shutil
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter, defaultdict
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from manager.format import ExpertMetadata  # noqa: E402
from manager.text import normalize_instruction  # noqa: E402
from sim_eval.libero import task_list as libero_task_list  # noqa: E402

#: Bump when the generated catalog changes, so an old cached file is not reused.
GENERATOR_VERSION = 1
#: name, share of the uploads, hidden size, layers, parameters
BACKBONES = [
    ("openvla-7b", 0.45, 4096, 32, 7_541_237_184),
    ("pi0-3b", 0.30, 2048, 18, 3_300_000_000),
    ("octo-base", 0.15, 768, 12, 93_000_000),
    ("smolvla-450m", 0.10, 960, 16, 450_000_000),
]
VERSION_CHOICES = [1, 1, 2, 2, 3, 3, 4, 4, 5, 6, 8, 12]  # per (task, backbone); mean 4.25
BATCH = 2000
KINDS = ("healthz", "exact", "filtered", "cursor")
PRIME_SECONDS = 10.0
CHECK_EVERY = 10
OPEN_SPREAD_S = 0.5  # each client process opens its connections over this long
#: With --repeats, a run counts as quiet when processes outside the benchmark used less than this share of the
#: CPU; the worst p99 among quiet runs is reported (conservative), else the least disturbed run, flagged.
QUIET_OTHER_SHARE = 0.10
CURSOR_LIMIT = 100
FILTER_SORTS = ("-created_at", "-success_rate", "name")
FILTER_LIMITS = (20, 50)


# =========================================================================== the catalog
def libero_tasks() -> list[tuple[str, str]]:
    """(suite, instruction) of the 40 LIBERO tasks."""
    return [(t["suite"], t["instruction"]) for t in libero_task_list()]


@dataclass(frozen=True)
class Upload:
    instruction: str
    suite: str
    backbone: int  # index into BACKBONES


def plan_uploads(n: int, seed: int) -> list[Upload]:
    """n uploads: tasks x variants, each on one or two backbones with 1-12 versions, in a shuffled order."""
    rng = random.Random(seed)
    base = libero_tasks()
    shares = [b[1] for b in BACKBONES]
    uploads: list[Upload] = []
    j = 0
    while len(uploads) < n:
        suite, text = base[j % len(base)]
        variant = j // len(base)
        instruction = text if variant == 0 else f"{text} in scene {variant}"
        first = rng.choices(range(len(BACKBONES)), shares)[0]
        backbones = {first}
        if rng.random() < 0.3:
            backbones.add(rng.choices(range(len(BACKBONES)), shares)[0])
        for b in sorted(backbones):
            uploads += [Upload(instruction, suite, b)] * rng.choice(VERSION_CHOICES)
        j += 1
    uploads = uploads[:n]
    rng.shuffle(uploads)  # versions of one task arrive interleaved with other uploads
    return uploads


def backbone_hash(index: int) -> str:
    return hashlib.sha256(f"lookup-scale-backbone/{BACKBONES[index][0]}".encode()).hexdigest()


def upload_metadata(up: Upload, rng: random.Random) -> ExpertMetadata:
    """What ``validate_expert_file`` would hand ``crud.create_expert`` for such an upload."""
    rank = rng.choices((8, 16, 32), (0.3, 0.5, 0.2))[0]
    targets = ("q_proj", "v_proj") if rng.random() < 0.7 else ("k_proj", "o_proj", "q_proj", "v_proj")
    tags = [up.suite, f"r{rank}", "real" if rng.random() < 0.1 else "sim"]
    if rng.random() < 0.05:
        tags.append("curated")
    if rng.random() < 0.2:
        tags.append("nightly")
    name = None
    if rng.random() < 0.2:
        name = f"{BACKBONES[up.backbone][0]}-{normalize_instruction(up.instruction).replace(' ', '-')[:60]}-r{rank}"
    return ExpertMetadata(
        task_instruction=up.instruction,
        backbone_hash=backbone_hash(up.backbone),
        rank=rank,
        alpha=float(2 * rank),
        target_modules=tuple(sorted(targets)),
        dtype="bfloat16" if rng.random() < 0.8 else "float32",
        name=name,
        tags=tuple(tags),
    )


def lora_bytes(meta: ExpertMetadata, backbone: int) -> int:
    _, _, hidden, layers, _ = BACKBONES[backbone]
    per = 2 if meta.dtype == "bfloat16" else 4
    assert meta.rank is not None and meta.target_modules is not None
    return meta.rank * 2 * hidden * len(meta.target_modules) * layers * per + 2048  # + header


def seed_catalog(url: str, n: int, seed: int, log: Any = print) -> dict[str, Any]:
    """Create the catalog at ``url`` (SQLite) with the registry's migrations and crud; returns counts."""
    from registry import crud, migrate
    from registry.db import Database
    from registry.schemas import BackboneCreate, EvaluationCreate
    from registry.settings import Settings
    from registry.uploads import default_name

    migrate.upgrade(url)
    db = Database(Settings(database_url=url))
    rng = random.Random(seed + 1)
    uploads = plan_uploads(n, seed)
    t0 = time.perf_counter()
    ids: list[int] = []
    try:
        with db.write() as session:
            for i, (name, _, _, _, params) in enumerate(BACKBONES):
                crud.create_backbone(session, data=BackboneCreate.model_validate(
                    {"hash": backbone_hash(i), "name": name, "architecture": "vla", "param_count": params,
                     "size_bytes": params * 2}))
        uploaders = ["trainer-a", "trainer-b", "trainer-c", "ci-nightly"]
        for start in range(0, len(uploads), BATCH):
            with db.write() as session:
                for k, up in enumerate(uploads[start : start + BATCH], start=start):
                    meta = upload_metadata(up, rng)
                    expert = crud.create_expert(
                        session,
                        metadata=meta,
                        name=meta.name or default_name(normalize_instruction(up.instruction)),
                        sha256=hashlib.sha256(f"lookup-scale/{seed}/{k}".encode()).hexdigest(),
                        size_bytes=lora_bytes(meta, up.backbone),
                        uploader=rng.choice(uploaders),
                    )
                    ids.append(expert.id)
            if len(ids) % (10 * BATCH) == 0 or len(ids) == n:
                log(f"  seeded {len(ids)}/{n} experts ({time.perf_counter() - t0:.0f}s)")
        evaluated = [i for i in ids if rng.random() < 0.3]
        n_evals = 0
        for start in range(0, len(evaluated), BATCH):
            with db.write() as session:
                for expert_id in evaluated[start : start + BATCH]:
                    expert = crud.get_expert(session, expert_id=expert_id)
                    skill = rng.random()
                    for run in range(rng.choice((1, 1, 2))):
                        episodes = 50
                        successes = sum(rng.random() < skill for _ in range(episodes))
                        crud.create_evaluation(
                            session,
                            expert_id=expert_id,
                            data=EvaluationCreate.model_validate({
                                "suite": next(t for t in expert.tags if t.startswith("libero")),
                                "task": expert.task_instruction, "episodes": episodes, "successes": successes,
                                "seeds": list(range(run * episodes, (run + 1) * episodes)),
                                "simulator_version": "mujoco-3.3", "suite_version": "libero-1.0",
                                "details": {"max_steps": 600},
                            }),
                            job_id=f"lookup-scale-{seed}-{expert_id}-{run}",
                            uploader="coral-eval",
                        )
                        n_evals += 1
        yanked = [i for i in ids if rng.random() < 0.03]
        with db.write() as session:
            for expert_id in yanked:
                crud.yank_expert(session, expert_id=expert_id)
    finally:
        db.dispose()
    log(f"  {n_evals} evaluations, {len(yanked)} yanked ({time.perf_counter() - t0:.0f}s)")
    return {"experts": len(ids), "evaluations": n_evals, "yanked": len(yanked)}


def cached_catalog(cache_dir: Path, n: int, seed: int) -> tuple[Path, float | None]:
    """The seeded SQLite catalog for (n, seed), made if missing; (path, seconds spent seeding or None if cached)."""
    from registry import migrate

    path = cache_dir / f"catalog-n{n}-seed{seed}-g{GENERATOR_VERSION}.db"
    if path.exists():
        t0 = time.perf_counter()
        before, after = migrate.upgrade(f"sqlite:///{path}")  # a cache made before a new migration
        if before != after:
            print(f"migrated the cached catalog {before} -> {after} in {time.perf_counter() - t0:.1f}s", flush=True)
            _self_contained(path)
        return path, None
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".seeding")
    for p in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
        p.unlink(missing_ok=True)
    print(f"seeding {n} experts into {path} (once; reused next time)", flush=True)
    t0 = time.perf_counter()
    seed_catalog(f"sqlite:///{tmp}", n, seed)
    _self_contained(tmp)
    tmp.rename(path)
    return path, time.perf_counter() - t0


def _self_contained(path: Path) -> None:
    """Fold the WAL into the database file, so the file alone can be copied."""
    with contextlib.closing(sqlite3.connect(path)) as conn:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        conn.execute("PRAGMA journal_mode=DELETE")


def copy_sqlite_to(src_url: str, dst_url: str) -> None:
    """Copy every catalog row (as the crud functions wrote it) into a migrated PostgreSQL database."""
    from sqlalchemy import func, select, text

    from registry.db import make_engine
    from registry.models import Base

    src, dst = make_engine(src_url), make_engine(dst_url)
    try:
        with src.connect() as s, dst.begin() as d:
            for table in Base.metadata.sorted_tables:  # parents before children
                if table.name == "catalog_state":
                    continue  # the migration's own row; the copy's inserts move it
                result = s.execution_options(yield_per=5000).execute(select(table))
                for chunk in result.mappings().partitions(5000):
                    d.execute(table.insert(), [dict(r) for r in chunk])
                if "id" in table.c and table.c.id.autoincrement is not False:
                    top = d.scalar(select(func.max(table.c.id)))
                    if top:
                        d.execute(text(f"SELECT setval(pg_get_serial_sequence('{table.name}', 'id'), {int(top)})"))
        with dst.connect().execution_options(isolation_level="AUTOCOMMIT") as d:
            d.execute(text("VACUUM ANALYZE"))
    finally:
        src.dispose()
        dst.dispose()


# =========================================================================== the requests
def messy(task: str, rng: random.Random) -> str:
    """The task as a person or an LLM planner might write it: other case, punctuation, spaces."""
    words = task.split()
    words[0] = words[0].capitalize()
    return "  " + " ".join(w.upper() if rng.random() < 0.2 else w for w in words) + ". "


def build_requests(db_url: str, n: int, seed: int) -> dict[str, list[tuple[str, str, Any]]]:
    """Per kind: (label, path, expectation) triples, drawn from the catalog itself."""
    from sqlalchemy import create_engine, text

    from registry import crud

    rng = random.Random(seed + 2)
    engine = create_engine(db_url)
    out: dict[str, list[tuple[str, str, Any]]] = {k: [] for k in KINDS}
    out["healthz"] = [("healthz", "/healthz", None)]
    try:
        with engine.connect() as conn:
            live = conn.execute(text(
                "SELECT min(task_instruction), normalized_instruction, backbone_hash, count(*) FROM experts "
                "WHERE NOT yanked GROUP BY normalized_instruction, backbone_hash")).all()
            for task, norm, h, count in rng.sample(live, min(n, len(live))):
                q = {"instruction": messy(task, rng), "backbone_hash": h, "sort": "-version", "limit": 500}
                out["exact"].append(("exact", "/api/v1/experts?" + urlencode(q), {"count": count, "instruction": norm}))
            tag_counts = conn.execute(text(
                "SELECT e.backbone_hash, t.tag, count(*) FROM expert_tags t JOIN experts e ON e.id = t.expert_id "
                "WHERE NOT e.yanked GROUP BY e.backbone_hash, t.tag")).all()
            weights = [c for _, _, c in tag_counts]
            for _ in range(n):
                h, tag, count = rng.choices(tag_counts, weights)[0]
                sort, limit = rng.choice(FILTER_SORTS), rng.choice(FILTER_LIMITS)
                q = {"backbone_hash": h, "tag": tag, "sort": sort, "limit": limit}
                out["filtered"].append((f"filtered sort={sort}", "/api/v1/experts?" + urlencode(q),
                                        {"count": count, "tag": tag, "backbone": h, "rows": min(limit, count)}))
            order: dict[str, list[Any]] = {}
            for h, created, expert_id in conn.execute(text(
                    "SELECT backbone_hash, created_at, id FROM experts WHERE NOT yanked ORDER BY created_at DESC, id DESC")):
                order.setdefault(h, []).append((created, expert_id))
            hashes = sorted(h for h in order if len(order[h]) > 1)
            for _ in range(n):
                h = rng.choices(hashes, [len(order[x]) for x in hashes])[0]
                count = len(order[h])
                # After the first page, before the last one where the backbone has them: a full page deep inside.
                pos = rng.randrange(CURSOR_LIMIT, count - CURSOR_LIMIT) if count > 2 * CURSOR_LIMIT else rng.randrange(1, count)
                created, expert_id = order[h][pos - 1]
                when = created if isinstance(created, datetime) else datetime.fromisoformat(str(created))
                cursor = crud.encode_cursor([when.replace(tzinfo=timezone.utc) if when.tzinfo is None else when, expert_id])
                q = {"backbone_hash": h, "limit": CURSOR_LIMIT, "cursor": cursor}
                out["cursor"].append(("cursor", "/api/v1/experts?" + urlencode(q),
                                      {"count": count, "rows": min(CURSOR_LIMIT, count - pos), "backbone": h}))
    finally:
        engine.dispose()
    return out


def check_body(expect: Any, body: bytes) -> str | None:
    """None if the answer matches the catalog, else what is wrong."""
    if expect is None:
        return None
    doc = json.loads(body)
    data = doc["data"]
    if doc["count"] != expect["count"]:
        return f"count {doc['count']} != {expect['count']}"
    if "instruction" in expect:  # exact lookup: every live version of the task, newest first
        if len(data) != expect["count"] or any(e["normalized_instruction"] != expect["instruction"] for e in data):
            return "rows of another task"
        versions = [e["version"] for e in data]
        if versions != sorted(versions, reverse=True):
            return "not newest version first"
        return None
    if len(data) != expect["rows"]:
        return f"{len(data)} rows, expected {expect['rows']}"
    if any(e["backbone_hash"] != expect["backbone"] or e["yanked"] for e in data):
        return "a row of another backbone, or yanked"
    if "tag" in expect and any(expect["tag"] not in e["tags"] for e in data):
        return "a row without the tag"
    return None


# =========================================================================== the client
class Connection:
    """One keep-alive HTTP/1.1 connection: the least client CPU per request we can get in Python."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.reconnects = -1

    async def open(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        self.reconnects += 1

    async def get(self, path: str) -> tuple[int, bytes, dict[str, str]]:
        for attempt in (0, 1):
            if self.writer is None or self.writer.is_closing():
                await self.open()
            assert self.reader is not None and self.writer is not None
            self.writer.write(f"GET {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nAccept: application/json\r\n\r\n".encode())
            try:
                head = await self.reader.readuntil(b"\r\n\r\n")
            except (asyncio.IncompleteReadError, ConnectionError):
                if attempt:  # closed before any answer: the server dropped an idle connection; resend once
                    raise
                self.writer = None
                continue
            lines = head.decode("latin-1").split("\r\n")
            status = int(lines[0].split(" ", 2)[1])
            headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
            if "content-length" in headers:
                body = await self.reader.readexactly(int(headers["content-length"]))
            else:
                parts = []
                while True:
                    size = int((await self.reader.readuntil(b"\r\n")).strip().split(b";")[0], 16)
                    chunk = await self.reader.readexactly(size + 2)
                    if size == 0:
                        break
                    parts.append(chunk[:-2])
                body = b"".join(parts)
            if headers.get("connection", "").lower() == "close":
                self.writer.close()
                self.writer = None
            return status, body, headers
        raise AssertionError("unreachable")


async def _client_loop(conn: Connection, reqs: list[tuple[str, str, Any]], kind: str, start: float, seconds: float,
                       interval: float | None, offset: float, rng: random.Random, out: dict[str, Any]) -> None:
    lat: dict[str, list[float]] = out["lat"]
    i = rng.randrange(len(reqs))
    n = 0
    end = start + seconds
    due = start + offset
    while True:
        if interval is not None:  # open loop: send at the scheduled time; latency counts from it
            now = time.monotonic()
            if due >= end:
                break
            if due > now:
                await asyncio.sleep(due - now)
            t0 = due
            due += interval
        else:
            t0 = time.monotonic()
            if t0 >= end:
                break
        label, path, expect = reqs[i % len(reqs)]
        i += 1
        try:
            status, body, headers = await conn.get(path)
        except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
            out["errors"].append(f"{type(exc).__name__}: {exc}")
            conn.writer = None
            continue
        done = time.monotonic()
        out["cache_hits"] += headers.get("x-coral-cache", "").startswith("hit")
        if status != 200:
            out["errors"].append(f"{status} {body[:200]!r}")
        else:
            n += 1
            if n % CHECK_EVERY == 1:  # the first answer of each client, then every 10th
                try:
                    wrong = check_body(expect, body)
                except (ValueError, KeyError, TypeError) as exc:
                    wrong = f"unreadable body: {exc}"
                if wrong:
                    out["errors"].append(f"wrong answer to {path[:120]}: {wrong}")
                out["checked"] += 1
        lat[label].append(done - t0)


def client_process(conn: Any, host: str, port: int, clients: int, first_client: int, total_clients: int) -> None:
    """One client process, kept for every phase of a backend: per phase, open ``clients`` connections,
    wait for the start time, run, send the results back; ``None`` ends it."""
    with contextlib.suppress(ImportError):
        import uvloop

        uvloop.install()

    async def phase(reqs: list[tuple[str, str, Any]], kind: str, seconds: float, rate: float | None, seed: int) -> dict[str, Any]:
        conns = [Connection(host, port) for _ in range(clients)]
        for c in conns:
            # Spread out, as robots connect at random times: a burst of connects is accepted by whichever
            # uvicorn worker wakes first, which then serves most of the keep-alive connections alone.
            await c.open()
            await asyncio.sleep(OPEN_SPREAD_S / clients)
        conn.send("ready")
        start_wall = conn.recv()
        start = time.monotonic() + (start_wall - time.time())
        out: dict[str, Any] = {"lat": defaultdict(list), "errors": [], "checked": 0, "cache_hits": 0}
        interval = None if rate is None else total_clients / rate
        rng = random.Random(seed)
        cpu0 = time.process_time()
        await asyncio.sleep(max(0.0, start - time.monotonic()))
        await asyncio.gather(*(
            _client_loop(c, reqs, kind, start, seconds, interval,
                         0.0 if interval is None else (first_client + k) * interval / total_clients, random.Random(rng.random()), out)
            for k, c in enumerate(conns)
        ))
        out["cpu_s"] = time.process_time() - cpu0
        out["reconnects"] = sum(c.reconnects for c in conns)
        for c in conns:
            if c.writer is not None:
                c.writer.close()
        out["lat"] = dict(out["lat"])
        return out

    while (job := conn.recv()) is not None:
        conn.send(asyncio.run(phase(*job)))


class ClientPool:
    """``procs`` client processes sharing ``clients`` connections, started once per server."""

    def __init__(self, host: str, port: int, clients: int, procs: int) -> None:
        ctx = mp.get_context("spawn")
        self.port = port
        self.clients = clients
        self.pipes: list[Any] = []
        self.procs: list[Any] = []
        procs = max(1, min(procs, clients))
        first = 0
        for p in range(procs):
            n = clients // procs + (1 if p < clients % procs else 0)
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=client_process, args=(child, host, port, n, first, clients), daemon=True)
            proc.start()
            self.pipes.append(parent)
            self.procs.append(proc)
            first += n

    def run(self, reqs: list[tuple[str, str, Any]], kind: str, seconds: float, rate: float | None,
            seed: int) -> None:
        """Start one phase: returns at its start time (``collect`` waits for its end)."""
        for p, parent in enumerate(self.pipes):
            parent.send((reqs, kind, seconds, rate, seed * 1000 + p))
        for parent in self.pipes:
            if not parent.poll(120):
                raise RuntimeError("a client process did not get ready within 120 s")
            parent.recv()
        start = time.time() + 0.2
        for parent in self.pipes:
            parent.send(start)
        time.sleep(max(0.0, start - time.time()))

    def collect(self, seconds: float) -> list[dict[str, Any]]:
        results = []
        for parent in self.pipes:
            if not parent.poll(seconds + 120):
                raise RuntimeError("a client process did not finish")
            results.append(parent.recv())
        return results

    def close(self) -> None:
        for parent in self.pipes:
            with contextlib.suppress(OSError):
                parent.send(None)
        for proc in self.procs:
            proc.join(10)
            if proc.is_alive():
                proc.kill()


# =========================================================================== measuring one phase
def _cpu_of(procs: list[Any]) -> float:
    """CPU seconds so far of these processes plus their children that have exited (reaped), so that the
    difference of two samples counts short-lived children too (PostgreSQL's parallel workers, closed backends)."""
    import psutil

    total = 0.0
    for p in procs:
        with contextlib.suppress(psutil.Error):
            t = p.cpu_times()
            total += t.user + t.system + t.children_user + t.children_system
    return total


def _tree_cpu(pid: int) -> float:
    """CPU seconds so far of a process and its descendants (``coral serve`` and its uvicorn workers)."""
    import psutil

    try:
        root = psutil.Process(pid)
        return _cpu_of([root, *root.children(recursive=True)])
    except psutil.Error:
        return 0.0


def _postgres_cpu() -> float:
    """CPU seconds so far of the PostgreSQL server (postmaster, backends, workers)."""
    import psutil

    return _cpu_of([p for p in psutil.process_iter(["name"]) if (p.info["name"] or "").startswith("postgres")])


def _connections_per_worker(server_pid: int, port: int) -> list[int]:
    """Established client connections held by each process of the server, most first."""
    import psutil

    counts = []
    try:
        procs = [psutil.Process(server_pid), *psutil.Process(server_pid).children(recursive=True)]
    except psutil.Error:
        return []
    for p in procs:
        with contextlib.suppress(psutil.Error):
            n = sum(1 for c in p.net_connections(kind="tcp") if c.laddr and c.laddr.port == port and c.status == "ESTABLISHED")
            if n:
                counts.append(n)
    return sorted(counts, reverse=True)


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))] if s else float("nan")


class Writer:
    """Posts evaluations through the API at a steady rate while a phase runs: each one changes an expert's
    success rate, so it moves the catalog generation and empties every worker's page cache."""

    def __init__(self, api: str, token: str, expert_ids: list[int], per_second: float, seed: int) -> None:
        self.api, self.token, self.ids, self.per_second = api, token, expert_ids, per_second
        self.rng = random.Random(seed)
        self.done = 0
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> dict[str, Any]:
        self._stop.set()
        if self._thread:
            self._thread.join(30)
        out = {"writes": self.done, "write_errors": len(self.errors), "first_write_errors": self.errors[:3]}
        self.done, self.errors = 0, []
        return out

    def _run(self) -> None:
        import httpx

        interval = 1.0 / self.per_second
        due = time.monotonic()
        with httpx.Client(timeout=30, headers={"Authorization": f"Bearer {self.token}"}) as client:
            while not self._stop.is_set():
                due += interval
                expert_id = self.rng.choice(self.ids)
                episodes = 20
                body = {"suite": "bench", "task": "bench", "episodes": episodes, "successes": self.rng.randrange(episodes + 1),
                        "job_id": uuid.uuid4().hex}
                try:
                    r = client.post(f"{self.api}/experts/{expert_id}/evaluations", json=body)
                    if r.status_code == 201:
                        self.done += 1
                    else:
                        self.errors.append(f"{r.status_code} {r.text[:200]}")
                except httpx.HTTPError as exc:
                    self.errors.append(repr(exc))
                self._stop.wait(max(0.0, due - time.monotonic()))


def run_phase(pool: ClientPool, server_pid: int, reqs: list[tuple[str, str, Any]], kind: str, seconds: float,
              rate: float | None, seed: int, writer: Writer | None = None) -> dict[str, Any]:
    import psutil

    pool.run(reqs, kind, seconds, rate, seed)
    if writer is not None:
        writer.start()
    split = _connections_per_worker(server_pid, pool.port)
    cpu0, srv0, pg0 = psutil.cpu_times(), _tree_cpu(server_pid), _postgres_cpu()
    t0 = time.monotonic()
    results = pool.collect(seconds)
    wall = time.monotonic() - t0
    writes = writer.stop() if writer is not None else None
    cpu1, srv1, pg1 = psutil.cpu_times(), _tree_cpu(server_pid), _postgres_cpu()
    busy = (sum(cpu1) - cpu1.idle - getattr(cpu1, "iowait", 0)) - (sum(cpu0) - cpu0.idle - getattr(cpu0, "iowait", 0))
    elapsed_cpu = sum(cpu1) - sum(cpu0)
    ncpu = os.cpu_count() or 1
    lat: dict[str, list[float]] = defaultdict(list)
    errors: list[str] = []
    for r in results:
        for label, xs in r["lat"].items():
            lat[label] += xs
        errors += r["errors"]
    every = [x for xs in lat.values() for x in xs]
    client_cpu = sum(r["cpu_s"] for r in results)
    span = min(wall, seconds + 0.5)

    def stats(xs: list[float]) -> dict[str, Any]:
        return {
            "requests": len(xs),
            "rps": round(len(xs) / seconds, 1),
            "p50_ms": round(1000 * statistics.median(xs), 2) if xs else None,
            "p95_ms": round(1000 * pct(xs, 0.95), 2) if xs else None,
            "p99_ms": round(1000 * pct(xs, 0.99), 2) if xs else None,
            "max_ms": round(1000 * max(xs), 2) if xs else None,
        }

    res: dict[str, Any] = {
        **stats(every),
        "mode": ("closed" if rate is None else "paced") + ("+writes" if writes is not None else ""),
        **(writes or {}),
        "offered_rps": None if rate is None else round(rate, 1),
        "errors": len(errors),
        "first_errors": errors[:3],
        "checked_bodies": sum(r["checked"] for r in results),
        # Answered from the replica's page cache (registry.catalog_cache), by the X-Coral-Cache header.
        "cache_hit_share": round(sum(r["cache_hits"] for r in results) / max(1, len(every)), 3),
        # How the keep-alive connections landed on the uvicorn worker processes (accepted by whichever woke first).
        "connections_per_worker": split,
        "reconnects": sum(r["reconnects"] for r in results),
        "cpu": {
            "machine_busy_share": round(busy / elapsed_cpu, 3) if elapsed_cpu else None,
            "client_share": round(client_cpu / (span * ncpu), 3),
            "server_share": round((srv1 - srv0) / (span * ncpu), 3),
            "postgres_share": round((pg1 - pg0) / (span * ncpu), 3),
            # Everything else on the machine (other users' work, the kernel's share not charged to us).
            "other_share": round(max(0.0, busy / elapsed_cpu - (client_cpu + (srv1 - srv0) + (pg1 - pg0))
                                     / (span * ncpu)), 3) if elapsed_cpu else None,
            "loadavg_1m": round(os.getloadavg()[0], 2),
        },
    }
    if len(lat) > 1:
        res["by_label"] = {label: stats(xs) for label, xs in sorted(lat.items())}
    return res


# =========================================================================== query plans
def explain(db_url: str, reqs: dict[str, list[tuple[str, str, Any]]], repeats: int = 20) -> dict[str, Any]:
    """Capture the SQL ``crud.list_experts`` runs for one request of each kind; its plan and in-process time."""
    from urllib.parse import parse_qsl, urlsplit

    from sqlalchemy import event

    from registry import crud
    from registry.db import Database
    from registry.settings import Settings

    db = Database(Settings(database_url=db_url))
    dialect = db.dialect
    out: dict[str, Any] = {}
    try:
        for kind in ("exact", "filtered", "cursor"):
            for label, path, _ in _one_per_label(reqs[kind]):
                query = dict(parse_qsl(urlsplit(path).query))
                filters = crud.ExpertFilters(backbone_hash=query.get("backbone_hash"), instruction=query.get("instruction"),
                                             tags=(query["tag"],) if "tag" in query else ())
                kw: dict[str, Any] = {"filters": filters, "sort": query.get("sort", "-created_at"), "limit": int(query.get("limit", 100)),
                      "cursor": query.get("cursor")}
                captured: list[tuple[str, Any]] = []

                def grab(conn: Any, cursor: Any, statement: str, parameters: Any, context: Any, executemany: bool) -> None:
                    if statement.lstrip().upper().startswith("SELECT"):
                        captured.append((statement, parameters))  # noqa: B023

                event.listen(db.engine, "before_cursor_execute", grab)
                with db.read() as session:
                    crud.list_experts(session, **kw)
                event.remove(db.engine, "before_cursor_execute", grab)
                times = []
                for _ in range(repeats):
                    with db.read() as session:
                        t0 = time.perf_counter()
                        crud.list_experts(session, **kw)
                        times.append(time.perf_counter() - t0)
                plans = []
                with db.engine.connect() as conn:
                    for statement, params in captured:
                        prefix = "EXPLAIN QUERY PLAN " if dialect == "sqlite" else "EXPLAIN (ANALYZE, BUFFERS) "
                        rows = conn.exec_driver_sql(prefix + statement, params).all()
                        plan = [r[-1] for r in rows] if dialect == "sqlite" else [r[0] for r in rows]
                        plans.append({"sql": " ".join(statement.split())[:600], "plan": plan})
                out[label] = {"crud_list_experts_median_ms": round(1000 * statistics.median(times), 2),
                              "queries": plans}
    finally:
        db.dispose()
    return out


def _one_per_label(reqs: list[tuple[str, str, Any]]) -> list[tuple[str, str, Any]]:
    """One request per label, the one whose expected count is largest (the expensive end)."""
    best: dict[str, tuple[str, str, Any]] = {}
    for r in reqs:
        if r[0] not in best or (r[2] or {}).get("count", 0) > (best[r[0]][2] or {}).get("count", 0):
            best[r[0]] = r
    return [best[k] for k in sorted(best)]


# =========================================================================== one backend
def bench_backend(backend: str, catalog: Path, work: Path, args: argparse.Namespace,
                  server_env: dict[str, str] | None = None, label: str = "") -> dict[str, Any]:
    from registry import migrate
    from tests.support.server import LiveRegistry, TempPostgresDatabase

    data = work / (backend + (f"-{label}" if label else ""))
    data.mkdir(parents=True, exist_ok=True)
    sqlite_file = data / "coral.db"
    shutil.copyfile(catalog, sqlite_file)
    sqlite_url = f"sqlite:///{sqlite_file}"
    migrate.upgrade(sqlite_url)  # the cached catalog may predate a migration
    with contextlib.ExitStack() as stack:
        database_url: str | None = None
        t0 = time.perf_counter()
        if backend == "postgresql":
            database_url = stack.enter_context(TempPostgresDatabase())
            migrate.upgrade(database_url)
            copy_sqlite_to(sqlite_url, database_url)
            print(f"  copied the catalog into a fresh PostgreSQL database in {time.perf_counter() - t0:.1f}s", flush=True)
        reqs = build_requests(sqlite_url, 4000, args.seed)
        plans = explain(database_url or sqlite_url, reqs) if args.explain else None
        if plans:
            for label, p in plans.items():
                print(f"  {label}: crud.list_experts {p['crud_list_experts_median_ms']} ms in process")
                for q in p["queries"]:
                    print(f"    {q['sql'][:140]}")
                    for line in q["plan"]:
                        print(f"      {line}")
        if args.explain_only:
            return {"backend": backend, "phases": {}, "plans": plans}
        env = {"CORAL_LOG_LEVEL": "warning", **(server_env or {})}
        reg = stack.enter_context(LiveRegistry(data, database_url=database_url, env=env, workers=args.workers))
        server_pid = reg.proc.pid if reg.proc else 0
        pool = ClientPool("127.0.0.1", reg.port, args.clients, args.client_procs)
        stack.callback(pool.close)
        # Warm every worker's pool, statement caches and the page cache.
        run_phase(pool, server_pid, reqs["exact"] + reqs["filtered"] + reqs["cursor"], "mixed",
                  min(3.0, args.seconds), None, args.seed)
        phases: dict[str, Any] = {}

        writer = None
        if args.writes_per_second > 0:
            with contextlib.closing(sqlite3.connect(sqlite_file)) as conn:
                live_ids = [i for (i,) in conn.execute("SELECT id FROM experts WHERE NOT yanked")]
            writer = Writer(reg.api, reg.token("write"), live_ids, args.writes_per_second, args.seed)

        def measured(kind: str, rate: float | None, with_writes: bool = False) -> dict[str, Any]:
            """The phase ``--repeats`` times; which run counts: see ``QUIET_OTHER_SHARE``."""
            runs = [run_phase(pool, server_pid, reqs[kind], kind, args.seconds, rate, args.seed + i,
                              writer if with_writes else None) for i in range(args.repeats)]
            for r in runs:
                mode = ("closed" if rate is None else f"paced at {rate:.0f}/s") + (f"+{r['writes']}w" if with_writes else "")
                print(f"  {kind:<9}{mode:<18}{r['rps']:>8.1f}{r['p50_ms']!s:>9}{r['p95_ms']!s:>9}{r['p99_ms']!s:>9}"
                      f"{r['errors']:>7}   client {r['cpu']['client_share']:.0%} server {r['cpu']['server_share']:.0%}"
                      f" pg {r['cpu']['postgres_share']:.0%} other {r['cpu']['other_share']:.0%}"
                      f" conns/worker {'+'.join(map(str, r['connections_per_worker']))}"
                      f" load {r['cpu']['loadavg_1m']} cache hits {r['cache_hit_share']:.0%}", flush=True)
            # The worst p99 among the runs on a quiet machine (others under QUIET_OTHER_SHARE of the CPU);
            # if none was quiet, the least disturbed one, flagged.
            quiet = [r for r in runs if (r["cpu"]["other_share"] or 0.0) < QUIET_OTHER_SHARE]
            best = dict(max(quiet, key=lambda r: r["p99_ms"] or 0.0) if quiet
                        else min(runs, key=lambda r: r["cpu"]["other_share"] or 0.0))
            best["disturbed"] = not quiet
            if len(runs) > 1:
                best["repeats"] = [{k: r[k] for k in ("rps", "p50_ms", "p95_ms", "p99_ms", "errors")}
                                   | {"other_share": r["cpu"]["other_share"]} for r in runs]
                best["errors_in_all_repeats"] = sum(r["errors"] for r in runs)
            return best

        def prime(kind: str) -> dict[str, Any]:
            """``--prime-seconds`` of the kind's own closed-loop traffic, unmeasured, before its phases: the steady state of a
            read-mostly catalog (queries asked before at this generation) instead of first sightings. Through the
            same 64 connections, so both workers' caches warm (each keeps its own)."""
            r = run_phase(pool, server_pid, reqs[kind], kind, args.prime_seconds, None, args.seed + 99)
            return {"requests": r["requests"], "seconds": args.prime_seconds, "cache_hit_share": r["cache_hit_share"]}

        for kind in KINDS:
            if args.prime and kind != "healthz":
                primed = prime(kind)
                print(f"  {kind:<9}primed: {primed['requests']} requests in {primed['seconds']}s, "
                      f"cache hits {primed['cache_hit_share']:.0%}", flush=True)
            closed = measured(kind, None)
            phases[kind] = {"closed": closed}
            for fraction in args.fractions:
                phases[kind][paced_mode(fraction)] = measured(kind, max(1.0, fraction * closed["rps"]))
            if writer is not None:
                phases[kind]["closed_writes"] = measured(kind, None, with_writes=True)
        health = reg.proc is not None and reg.proc.poll() is None
    base = phases["healthz"]
    for kind in KINDS[1:]:
        for mode in phases[kind]:
            r, b = phases[kind][mode], base[mode]
            r["vs_healthz"] = {
                "rps_ratio": round(r["rps"] / b["rps"], 3) if b["rps"] else None,
                "p99_ratio": round(r["p99_ms"] / b["p99_ms"], 2) if b["p99_ms"] else None,
            }
            r["p99_under_50ms"] = bool(r["p99_ms"] is not None and r["p99_ms"] < 50 and r["errors"] == 0)
    return {"backend": backend, "variant": label or "default", "server_env": env, "server_alive_after": health,
            "phases": phases, "plans": plans}


def paced_mode(fraction: float) -> str:
    return f"paced_{round(100 * fraction)}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--experts", type=int, default=100_000, help="catalog size (bounded to 1,000,000)")
    ap.add_argument("--clients", type=int, default=64, help="concurrent keep-alive clients (bounded to 1000)")
    ap.add_argument("--client-procs", type=int, default=2, help="client processes the clients are spread over")
    ap.add_argument("--seconds", type=float, default=10.0, help="duration of each phase (bounded to 600)")
    ap.add_argument("--backends", default="sqlite,postgresql")
    ap.add_argument("--workers", type=int, default=2, help="uvicorn workers of `coral serve`")
    ap.add_argument("--paced-fraction", default="0.5",
                    help="paced runs offer this share of the closed-loop rps (comma-separated for several, e.g. 0.5,0.25)")
    ap.add_argument("--repeats", type=int, default=1,
                    help="run each phase this many times (a shared machine): the worst p99 among runs with under 10%% "
                         "of the CPU used by other processes is reported; all are recorded")
    ap.add_argument("--cache-dir", type=Path, default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "coral-bench",
                    help="where the seeded catalog is kept between runs")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--explain", action="store_true", help="record query plans and in-process crud time per kind")
    ap.add_argument("--explain-only", action="store_true", help="the query plans only, no server and no load")
    ap.add_argument("--quick", action="store_true", help="smoke size: --experts 2000 --seconds 2")
    ap.add_argument("--work-dir", type=Path, help="keep data dirs and server logs here (default: a temp dir, removed)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--writes-per-second", type=float, default=0.0,
                    help="also run each kind closed-loop while evaluations are posted at this rate (each one empties "
                         "the page caches)")
    ap.add_argument("--prime", action="store_true",
                    help="before each kind's phases, --prime-seconds of its own traffic, unmeasured (the steady state of a read-mostly "
                         "catalog: queries seen before at this generation; the cache still holds only what fits)")
    ap.add_argument("--prime-seconds", type=float, default=PRIME_SECONDS, help="length of each --prime phase")
    ap.add_argument("--server-env", action="append", default=[], metavar="CORAL_X=V",
                    help="environment of the measured `coral serve` (repeat for several)")
    ap.add_argument("--baseline-env", action="append", default=[], metavar="CORAL_X=V",
                    help="also measure, first and in the same run, a `coral serve` with these variables (e.g. "
                         "CORAL_HTTP_PARSER=h11), and print the ratios against it")
    args = ap.parse_args(argv)

    def env_pairs(items: list[str], flag: str) -> dict[str, str]:
        out = {}
        for item in items:
            key, sep, value = item.partition("=")
            if not sep or not key.startswith("CORAL_"):
                ap.error(f"{flag} {item!r}: give CORAL_NAME=value")
            out[key] = value
        return out

    args.server_env_map = env_pairs(args.server_env, "--server-env")
    args.baseline_env_map = env_pairs(args.baseline_env, "--baseline-env")
    if args.explain_only:
        args.explain = True
    if args.quick:
        args.experts, args.seconds = min(args.experts, 2000), min(args.seconds, 2.0)
    args.experts = max(100, min(args.experts, 1_000_000))
    args.clients = max(1, min(args.clients, 1000))
    args.seconds = max(1.0, min(args.seconds, 600.0))
    args.repeats = max(1, min(args.repeats, 10))
    try:
        args.fractions = [float(f) for f in args.paced_fraction.split(",") if f.strip()]
    except ValueError:
        ap.error(f"--paced-fraction {args.paced_fraction!r}: give numbers in (0, 1], e.g. 0.5,0.25")
    if not args.fractions or not all(0 < f <= 1 for f in args.fractions):
        ap.error(f"--paced-fraction {args.paced_fraction!r}: give numbers in (0, 1], e.g. 0.5,0.25")
    quick_out = Path(tempfile.gettempdir()) / "lookup_scale_quick.json"  # smoke figures do not belong in results/
    out_path = args.out or (quick_out if args.quick else REPO / "benchmarks" / "results" / "lookup_scale.json")
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = set(backends) - {"sqlite", "postgresql"}
    if unknown:
        ap.error(f"unknown backend(s) {sorted(unknown)}: use sqlite and/or postgresql")

    from tests.support.server import postgres_available

    catalog, seed_s = cached_catalog(args.cache_dir, args.experts, args.seed)
    with contextlib.closing(sqlite3.connect(catalog)) as conn:
        contents = {
            "experts": conn.execute("SELECT count(*) FROM experts").fetchone()[0],
            "yanked": conn.execute("SELECT count(*) FROM experts WHERE yanked").fetchone()[0],
            "evaluated_experts": conn.execute("SELECT count(*) FROM experts WHERE success_rate IS NOT NULL").fetchone()[0],
            "evaluations": conn.execute("SELECT count(*) FROM evaluations").fetchone()[0],
            "tasks": conn.execute("SELECT count(DISTINCT normalized_instruction) FROM experts").fetchone()[0],
            "task_backbone_pairs": conn.execute("SELECT count(*) FROM (SELECT DISTINCT normalized_instruction, backbone_hash FROM experts)").fetchone()[0],
            "experts_per_backbone": dict(Counter({name: 0 for name, *_ in BACKBONES}) | Counter(dict(conn.execute(
                "SELECT b.name, count(*) FROM experts e JOIN backbones b ON b.hash = e.backbone_hash GROUP BY b.name").fetchall()))),
            "tags": dict(conn.execute("SELECT tag, count(*) FROM expert_tags GROUP BY tag ORDER BY 2 DESC").fetchall()),
        }
    how = f"seeded in {seed_s:.0f}s" if seed_s else "cached"
    print(f"catalog: {catalog} ({how}): {contents['experts']} experts, "
          f"{contents['tasks']} tasks, {contents['evaluations']} evaluations, {contents['yanked']} yanked", flush=True)
    load0 = os.getloadavg()
    results = []
    with contextlib.ExitStack() as stack:
        work = args.work_dir or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="coral-lookup-scale-")))
        for backend in backends:
            if backend == "postgresql" and not postgres_available():
                print("postgresql: skipped, the local server is not reachable")
                continue
            print(f"\n{backend}: {args.experts} experts, coral serve --workers {args.workers}, {args.clients} clients in "
                  f"{args.client_procs} processes, {args.seconds:g}s per phase", flush=True)
            print(f"  {'kind':<9}{'mode':<18}{'rps':>8}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}{'errors':>7}")
            if args.baseline_env_map:
                print(f"  baseline: {' '.join(f'{k}={v}' for k, v in args.baseline_env_map.items())}", flush=True)
                results.append(bench_backend(backend, catalog, work, args, args.baseline_env_map, "baseline"))
                print("  measured: " + (" ".join(f"{k}={v}" for k, v in args.server_env_map.items()) or "defaults"), flush=True)
            results.append(bench_backend(backend, catalog, work, args, args.server_env_map))
    doc = {
        "benchmark": "lookup_scale",
        "command": "benchmarks/lookup_scale.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "experts": args.experts,
        "catalog": contents,
        "seeding": ("crud.create_backbone/create_expert/create_evaluation/yank_expert in 2,000-upload transactions on the "
                    "Alembic schema; no blob files; PostgreSQL: the same rows copied, then VACUUM ANALYZE"),
        "seed_seconds": None if seed_s is None else round(seed_s, 1),
        "server": {"workers": args.workers, "log_level": "warning", "pool": "defaults (CORAL_DB_POOL_SIZE 10, overflow 20)"},
        "clients": args.clients,
        "client_processes": args.client_procs,
        "client": "asyncio keep-alive HTTP/1.1, one connection per client, every 10th body checked",
        "seconds_per_phase": args.seconds,
        "repeats": args.repeats,
        "repeat_kept": (f"the worst p99 among runs where processes outside the benchmark used < {QUIET_OTHER_SHARE:.0%} "
                        "of the CPU; if none, the least disturbed run ('disturbed': true)"),
        "paced_fractions": args.fractions,
        "target": "p99 < 50 ms",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                    "loadavg_before": [round(x, 2) for x in load0], "loadavg_after": [round(x, 2) for x in os.getloadavg()]},
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": results,
        "server_env": args.server_env_map,
        "primed": args.prime,
        "prime_seconds": args.prime_seconds if args.prime else None,
        "baseline_env": args.baseline_env_map,
    }
    if args.explain_only:
        return 0
    modes = ["closed", *(paced_mode(f) for f in args.fractions), *(["closed_writes"] if args.writes_per_second > 0 else [])]
    print("\nsummary: rps / p99 ms (target p99 < 50 ms)")
    print(f"  {'backend':<11}{'kind':<10}" + "".join(f"{m:>20}" for m in modes))
    for r in results:
        for kind in KINDS:
            cells = []
            for m in modes:
                ph = r["phases"][kind][m]
                met = "" if kind == "healthz" else (" ok" if ph["p99_under_50ms"] else " no")
                mark = "*" if ph.get("disturbed") else ""
                cells.append(f"{ph['rps']:>8} / {ph['p99_ms']!s:>7}{mark}{met:>3}")
            name = r["backend"] + ("[base]" if r.get("variant") == "baseline" else "")
            print(f"  {name:<11}{kind:<10}" + "".join(f"{c:>20}" for c in cells))
    pairs = [(b, r) for b in results for r in results
             if b.get("variant") == "baseline" and r.get("variant") == "default" and b["backend"] == r["backend"]]
    if pairs:
        print("\nagainst the baseline in this run: rps ratio / p99 ratio (measured / baseline)")
        for b, r in pairs:
            for kind in KINDS:
                cells = []
                for m in modes:
                    x, y = r["phases"][kind][m], b["phases"][kind][m]
                    rps = x["rps"] / y["rps"] if y["rps"] else float("nan")
                    p99 = x["p99_ms"] / y["p99_ms"] if y["p99_ms"] else float("nan")
                    cells.append(f"{rps:>7.2f}x / {p99:>5.2f}x")
                print(f"  {r['backend']:<11}{kind:<10}" + "".join(f"{c:>20}" for c in cells))
    if any(ph.get("disturbed") for r in results for k in KINDS for ph in r["phases"][k].values()):
        print(f"  * every run of that phase shared the machine with other work (>= {QUIET_OTHER_SHARE:.0%} of the CPU)")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\nwrote {out_path}")
    bad = any(ph.get("errors_in_all_repeats", ph["errors"]) for r in results for k in KINDS for ph in r["phases"][k].values())
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
