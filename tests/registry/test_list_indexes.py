"""Filtered lists at scale (migration 0005): same answers as a brute-force filter, from the indexes meant for them.

``expert_tags`` repeats its expert's ``backbone_hash`` and ``yanked`` so a tag-filtered
``count`` is one index range; these tests prove the copy stays right (on creation, on a
yank through crud and through a plain attribute set as ``coral fsck --repair`` does, and
after the migration's backfill), that counts and keyset pages equal a filter and sort
done in Python on both backends, and that SQLite's planner (no ANALYZE statistics, so
its choices are fixed by the schema) uses the new indexes. PostgreSQL's plans depend
on table statistics and are shown at 100,000 experts by ``benchmarks/lookup_scale.py --explain``.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from alembic import command
from sqlalchemy import event, select, text

from manager.format import ExpertMetadata
from registry import crud, migrate
from registry.db import Database
from registry.models import Evaluation, Expert, ExpertTag
from registry.schemas import BackboneCreate
from registry.settings import Settings
from tests.support.factories import fake_backbone_hash
from tests.support.server import TempPostgresDatabase, postgres_available

TAGS = ("sim", "real", "curated", "libero_goal", "r16")


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def fresh_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'lists.db'}"
        return
    if not postgres_available():
        pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL (start it: scripts/services.sh)")
    with TempPostgresDatabase() as url:
        yield url


@pytest.fixture
def catalog(fresh_url: str) -> Iterator[tuple[Database, list[str]]]:
    """240 experts on two backbones: random tags, some evaluated (ties included), some yanked."""
    migrate.upgrade(fresh_url)
    db = Database(Settings(database_url=fresh_url))
    rng = random.Random(5)
    backbones = [fake_backbone_hash("lists-a"), fake_backbone_hash("lists-b")]
    with db.write() as session:
        for h in backbones:
            crud.create_backbone(session, data=BackboneCreate.model_validate({"hash": h, "name": h[:8]}))
        for i in range(240):
            tags = tuple(t for t in TAGS if rng.random() < 0.4)
            meta = ExpertMetadata(
                task_instruction=f"task {i % 60}",
                backbone_hash=backbones[i % 2],
                rank=4,
                alpha=8.0,
                target_modules=("q_proj",),
                dtype="float32",
                tags=tags,
            )
            expert = crud.create_expert(
                session,
                metadata=meta,
                name=rng.choice(["alpha", "beta", f"n{i}"]),
                sha256=f"{i:064x}",
                size_bytes=1000 + i,
                uploader="t",
            )
            if rng.random() < 0.5:
                expert.success_rate = rng.choice([0.0, 0.5, 0.5, 0.9, 1.0])  # many ties
    with db.write() as session:
        ids = list(session.scalars(select(Expert.id)))
        for expert_id in rng.sample(ids, 20):
            crud.yank_expert(session, expert_id=expert_id)
    try:
        yield db, backbones
    finally:
        db.dispose()


def _tag_copies_agree(db: Database) -> None:
    with db.read() as session:
        rows = session.execute(
            select(ExpertTag.backbone_hash, ExpertTag.yanked, Expert.backbone_hash, Expert.yanked).join(
                Expert, Expert.id == ExpertTag.expert_id
            )
        ).all()
    assert rows and all(tb == eb and ty == ey for tb, ty, eb, ey in rows)


def test_tag_rows_follow_the_expert(catalog: tuple[Database, list[str]]) -> None:
    db, _ = catalog
    _tag_copies_agree(db)
    with db.read() as session:
        assert session.scalar(select(ExpertTag.yanked).where(ExpertTag.yanked)) is True  # some yanked rows are copied
    # A plain attribute set, as `coral fsck --repair` quarantines a row, is copied too.
    with db.write() as session:
        expert = session.scalars(select(Expert).join(ExpertTag).where(Expert.yanked.is_(False)).limit(1)).one()
        assert expert.tag_rows
        expert.yanked = True
        expert_id = expert.id
    _tag_copies_agree(db)
    with db.read() as session:
        assert set(session.scalars(select(ExpertTag.yanked).where(ExpertTag.expert_id == expert_id))) == {True}


def _all(db: Database, filters: crud.ExpertFilters, sort: str, limit: int) -> tuple[list[int], set[int]]:
    """Walk every page; returns the ids in page order and the set of counts the pages reported."""
    ids: list[int] = []
    counts: set[int] = set()
    cursor = None
    while True:
        with db.read() as session:
            rows, count, cursor = crud.list_experts(session, filters=filters, sort=sort, limit=limit, cursor=cursor)
        ids += [r.id for r in rows]
        counts.add(count)
        if not cursor:
            return ids, counts


def _expected(db: Database, filters: crud.ExpertFilters, sort: str) -> list[int]:
    with db.read() as session:
        experts = list(session.scalars(select(Expert)))
    keep = [
        e
        for e in experts
        if (not filters.backbone_hash or e.backbone_hash == filters.backbone_hash.lower())
        and (filters.include_yanked or not e.yanked)
        and all(t in e.tags for t in filters.tags)
    ]
    key = sort.lstrip("-")

    def value(e: Expert) -> Any:
        return -1.0 if key == "success_rate" and e.success_rate is None else getattr(e, key)

    return [e.id for e in sorted(keep, key=lambda e: (value(e), e.id), reverse=sort.startswith("-"))]


@pytest.mark.parametrize("sort", ["-success_rate", "success_rate", "name", "-name", "-created_at", "size_bytes"])
def test_counts_and_keyset_pages_equal_a_brute_force_filter(catalog: tuple[Database, list[str]], sort: str) -> None:
    db, backbones = catalog
    cases = [
        crud.ExpertFilters(backbone_hash=backbones[0], tags=("sim",)),
        crud.ExpertFilters(backbone_hash=backbones[1], tags=("curated", "r16")),
        crud.ExpertFilters(tags=("real",)),
        crud.ExpertFilters(tags=("sim",), include_yanked=True),
        crud.ExpertFilters(backbone_hash=backbones[0].upper(), tags=("libero_goal",)),
        crud.ExpertFilters(backbone_hash=backbones[0]),
        crud.ExpertFilters(tags=("no-such-tag",)),
    ]
    for filters in cases:
        want = _expected(db, filters, sort)
        for limit in (1, 7, 1000):
            got, counts = _all(db, filters, sort, limit)
            assert got == want, (filters, sort, limit)
            # Every page reports the total; a single full page counts its rows.
            assert counts == {len(want)}, (filters, sort, limit, counts)


def test_sqlite_plans_use_the_list_indexes(tmp_path: Path) -> None:
    """EXPLAIN QUERY PLAN of the SQL crud.list_experts sends: each filter and sort reads its index, nothing
    sorts it all."""
    url = f"sqlite:///{tmp_path / 'plans.db'}"
    migrate.upgrade(url)
    db = Database(Settings(database_url=url))
    h = fake_backbone_hash("plans")
    try:
        with db.write() as session:
            crud.create_backbone(session, data=BackboneCreate.model_validate({"hash": h, "name": "plans"}))
            for i in range(3):
                meta = ExpertMetadata(
                    task_instruction=f"plan task {i}",
                    backbone_hash=h,
                    rank=4,
                    alpha=8.0,
                    target_modules=("q_proj",),
                    dtype="float32",
                    tags=("sim",),
                )
                crud.create_expert(
                    session, metadata=meta, name=f"e{i}", sha256=f"{i:064x}", size_bytes=1, uploader=None
                )

        def plans(sort: str, limit: int, cursor: bool) -> list[list[str]]:
            filters = crud.ExpertFilters(backbone_hash=h, tags=("sim",))
            nxt = None
            if cursor:
                with db.read() as session:
                    nxt = crud.list_experts(session, filters=crud.ExpertFilters(backbone_hash=h), sort=sort, limit=1)[2]
                filters = crud.ExpertFilters(backbone_hash=h)
            seen: list[tuple[str, Any]] = []

            def grab(conn: Any, cur: Any, statement: str, parameters: Any, context: Any, many: bool) -> None:
                if statement.lstrip().startswith("SELECT"):
                    seen.append((statement, parameters))

            event.listen(db.engine, "before_cursor_execute", grab)
            try:
                with db.read() as session:
                    crud.list_experts(session, filters=filters, sort=sort, limit=limit, cursor=nxt)
            finally:
                event.remove(db.engine, "before_cursor_execute", grab)
            with db.engine.connect() as conn:
                return [[r[-1] for r in conn.exec_driver_sql("EXPLAIN QUERY PLAN " + s, p)] for s, p in seen]

        # limit 1 of 3 matches: the page query and the count query both run.
        page, count = plans("-success_rate", 1, False)
        assert any("ix_experts_backbone_success" in step for step in page) and not any(
            "TEMP B-TREE" in s for s in page
        ), page
        assert count == [
            "SEARCH expert_tags USING COVERING INDEX ix_expert_tags_tag_backbone "
            "(tag=? AND backbone_hash=? AND yanked=?)"
        ]
        page, _ = plans("name", 1, False)
        assert any("ix_experts_backbone_name" in step for step in page) and not any(
            "TEMP B-TREE FOR ORDER BY" in s for s in page
        ), page
        # The tag probe stays inside the primary-key index.
        assert any("COVERING INDEX sqlite_autoindex_expert_tags_1" in step for step in page), page
        # A keyset page starts at the cursor (a range on the sort key), for the default sort and by success.
        page, _ = plans("-created_at", 1, True)
        assert any(
            "ix_experts_backbone_hash_yanked (backbone_hash=? AND yanked=? AND created_at<?)" in s for s in page
        ), page
        page, _ = plans("-success_rate", 1, True)
        assert any("ix_experts_backbone_success (backbone_hash=? AND yanked=? AND <expr><?)" in s for s in page), page
    finally:
        db.dispose()


def test_migration_0005_backfills_tag_rows(fresh_url: str) -> None:
    """Rows written at 0004 get their expert's backbone and yanked flag, and the indexes exist, after the upgrade."""
    command.upgrade(migrate.alembic_config(fresh_url), "0004")
    db = Database(Settings(database_url=fresh_url))
    h = fake_backbone_hash("backfill")
    try:
        with db.engine.begin() as conn:
            conn.execute(
                text("INSERT INTO backbones (hash, name, created_at) VALUES (:h, 'b', CURRENT_TIMESTAMP)"), {"h": h}
            )
            for i, yanked in enumerate((False, True)):
                conn.execute(
                    text(
                        "INSERT INTO experts (id, name, task_instruction, normalized_instruction, backbone_hash, "
                        "rank, alpha, scaling, target_modules, modules_to_save, dtype, size_bytes, sha256, "
                        "format_version, version, tags, created_at, yanked) "
                        "VALUES (:i, 'e', 't', 't', :h, 4, 8.0, 'standard', '[]', '[]', 'float32', 1, :sha, "
                        '1, :v, \'["sim", "real"]\', CURRENT_TIMESTAMP, :y)'
                    ),
                    {"i": i + 1, "h": h, "sha": f"{i:064x}", "v": i + 1, "y": yanked},
                )
                for tag in ("sim", "real"):
                    conn.execute(
                        text("INSERT INTO expert_tags (expert_id, tag) VALUES (:i, :t)"), {"i": i + 1, "t": tag}
                    )
        migrate.upgrade(fresh_url)
        with db.read() as session:
            rows = sorted(
                session.execute(
                    select(ExpertTag.expert_id, ExpertTag.tag, ExpertTag.backbone_hash, ExpertTag.yanked)
                ).all()
            )
            assert rows == [(1, "real", h, False), (1, "sim", h, False), (2, "real", h, True), (2, "sim", h, True)]
            rows_, count, _ = crud.list_experts(
                session, filters=crud.ExpertFilters(backbone_hash=h, tags=("sim",)), limit=1
            )
            assert [e.id for e in rows_] == [1] and count == 1
        with db.engine.connect() as conn:
            if db.dialect == "sqlite":
                names = set(conn.execute(text("SELECT name FROM sqlite_master WHERE type = 'index'")).scalars())
            else:
                names = set(
                    conn.execute(text("SELECT indexname FROM pg_indexes WHERE schemaname = current_schema()")).scalars()
                )
        # SQLite cannot reflect the expression index, so the models == migrations test cannot see it: look here.
        assert {"ix_expert_tags_tag_backbone", "ix_experts_backbone_success", "ix_experts_backbone_name"} <= names
        assert "ix_expert_tags_tag" not in names
    finally:
        db.dispose()


def test_evaluations_keep_the_success_sort_in_step(catalog: tuple[Database, list[str]]) -> None:
    """A new evaluation moves the expert in the success sort (the index holds the expression, not a copy)."""
    db, backbones = catalog
    filters = crud.ExpertFilters(backbone_hash=backbones[0])
    with db.read() as session:
        last = crud.list_experts(session, filters=filters, sort="success_rate", limit=1)[0][0]
    from registry.schemas import EvaluationCreate

    with db.write() as session:
        crud.create_evaluation(
            session,
            expert_id=last.id,
            data=EvaluationCreate.model_validate({"suite": "s", "task": "t", "episodes": 4, "successes": 4}),
            job_id="lists-eval-1",
            uploader=None,
        )
    with db.read() as session:
        assert session.scalar(select(Evaluation.expert_id).where(Evaluation.job_id == "lists-eval-1")) == last.id
        perfect = set(
            session.scalars(
                select(Expert.id).where(
                    Expert.backbone_hash == backbones[0], Expert.success_rate == 1.0, Expert.yanked.is_(False)
                )
            )
        )
    got, _ = _all(db, filters, "-success_rate", 5)
    assert last.success_rate is None and last.id in got[: len(perfect)]
    assert got == _expected(db, filters, "-success_rate")
