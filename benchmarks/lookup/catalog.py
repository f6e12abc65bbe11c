"""The benchmark's catalog: experts made by the registry's own code (migrations, ``crud``) into a SQLite
file cached between runs, and its copy into a migrated PostgreSQL database."""

from __future__ import annotations

import contextlib
import hashlib
import random
import sqlite3
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from manager.format import ExpertMetadata
from manager.text import normalize_instruction
from sim_eval.libero import task_list as libero_task_list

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
                crud.create_backbone(
                    session,
                    data=BackboneCreate.model_validate(
                        {
                            "hash": backbone_hash(i),
                            "name": name,
                            "architecture": "vla",
                            "param_count": params,
                            "size_bytes": params * 2,
                        }
                    ),
                )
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
                            data=EvaluationCreate.model_validate(
                                {
                                    "suite": next(t for t in expert.tags if t.startswith("libero")),
                                    "task": expert.task_instruction,
                                    "episodes": episodes,
                                    "successes": successes,
                                    "seeds": list(range(run * episodes, (run + 1) * episodes)),
                                    "simulator_version": "mujoco-3.3",
                                    "suite_version": "libero-1.0",
                                    "details": {"max_steps": 600},
                                }
                            ),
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


def catalog_contents(catalog: Path) -> dict[str, Any]:
    """What the cached catalog holds: the counts the result document records."""
    with contextlib.closing(sqlite3.connect(catalog)) as conn:
        return {
            "experts": conn.execute("SELECT count(*) FROM experts").fetchone()[0],
            "yanked": conn.execute("SELECT count(*) FROM experts WHERE yanked").fetchone()[0],
            "evaluated_experts": conn.execute("SELECT count(*) FROM experts WHERE success_rate IS NOT NULL").fetchone()[
                0
            ],
            "evaluations": conn.execute("SELECT count(*) FROM evaluations").fetchone()[0],
            "tasks": conn.execute("SELECT count(DISTINCT normalized_instruction) FROM experts").fetchone()[0],
            "task_backbone_pairs": conn.execute(
                "SELECT count(*) FROM (SELECT DISTINCT normalized_instruction, backbone_hash FROM experts)"
            ).fetchone()[0],
            "experts_per_backbone": dict(
                Counter({name: 0 for name, *_ in BACKBONES})
                | Counter(
                    dict(
                        conn.execute(
                            "SELECT b.name, count(*) FROM experts e JOIN backbones b ON b.hash = e.backbone_hash "
                            "GROUP BY b.name"
                        ).fetchall()
                    )
                )
            ),
            "tags": dict(conn.execute("SELECT tag, count(*) FROM expert_tags GROUP BY tag ORDER BY 2 DESC").fetchall()),
        }
