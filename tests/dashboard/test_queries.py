"""The dashboard's own reads on real databases: a migrated SQLite file and the local PostgreSQL.

They use SQL the API does not (epoch arithmetic for the chart's time buckets,
JSON extraction for the base success), which differs between the two engines,
so each check runs on both.
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import insert

from manager.selection import select_for_budget
from registry import migrate
from registry.dashboard import base_success, experts_table, freshness, overview
from registry.dashboard.charts import steps_from_uploads
from registry.dashboard.views import TableState
from registry.db import Database
from registry.models import Backbone, Evaluation, Expert
from registry.schemas import ExpertPublic
from registry.settings import Settings
from tests.support.factories import fake_backbone_hash
from tests.support.server import TempPostgresDatabase, postgres_available

BB = fake_backbone_hash("queries")
OTHER = fake_backbone_hash("other")
N = 400


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def db(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Database]:
    if request.param == "sqlite":
        settings = Settings(data_dir=tmp_path_factory.mktemp("dash-sqlite"))
        yield from _seeded(settings)
        return
    if not postgres_available():
        pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL")
    with TempPostgresDatabase() as url:
        yield from _seeded(Settings(data_dir=tmp_path_factory.mktemp("dash-pg"), database_url=url))


def _seeded(settings: Settings) -> Iterator[Database]:
    migrate.upgrade(settings.database_url)
    database = Database(settings)
    rng = random.Random(3)
    t0 = datetime(2025, 6, 1, tzinfo=timezone.utc)
    experts: list[dict[str, Any]] = []
    evaluations: list[dict[str, Any]] = []
    for i in range(N):
        task = f"pick up object {rng.randrange(120)} and place it in the basket"
        # Irregular times on whole milliseconds (SQLite's julianday keeps milliseconds).
        created = t0 + timedelta(milliseconds=rng.randrange(0, 90 * 86_400_000))
        rate = None if i % 9 == 0 else rng.randrange(0, 51) / 50
        experts.append(
            {
                "id": i + 1,
                "name": f"e{i + 1}",
                "task_instruction": task.upper() if i % 7 == 0 else task,
                "normalized_instruction": task,
                "backbone_hash": BB if i % 10 else OTHER,
                "rank": 4 + i % 3 * 4,
                "alpha": 8.0,
                "scaling": "standard",
                "target_modules": ["q"],
                "modules_to_save": [],
                "dtype": "float32",
                "size_bytes": rng.randrange(1000, 90_000),
                "sha256": f"{i:064x}",
                "format_version": 1,
                "version": i + 1,
                "tags": [],
                "uploader": "t",
                "created_at": created,
                "yanked": i % 23 == 0,
                "yanked_at": None,
                "success_rate": rate,
            }
        )
        if rate is not None:
            details: dict[str, Any] = {"base_success_rate": round(rng.random() * 0.5, 3)} if i % 4 else {}
            if i in (5, 6):  # malformed: shown and sorted as unknown, never a failed cast
                details = {"base_success_rate": "n/a" if i == 5 else True}
            if i == 10:  # another farm's spelling
                details = {"baseline_success_rate": 0.3}
            for k in range(1 + i % 2):
                last = k == i % 2  # an earlier evaluation says 0.99: the page must show the latest
                evaluations.append(
                    {
                        "expert_id": i + 1,
                        "suite": "s",
                        "task": task,
                        "episodes": 50,
                        "successes": int(rate * 50),
                        "success_rate": int(rate * 50) / 50,
                        "seeds": [],
                        "simulator_version": None,
                        "suite_version": None,
                        "details": details if last else {"base_success_rate": 0.99},
                        "job_id": f"j{i}-{k}",
                        "uploader": "t",
                        "created_at": created + timedelta(hours=k + 1),
                    }
                )
    for e in experts:
        e["success_rate"] = next(
            (ev["success_rate"] for ev in reversed(evaluations) if ev["expert_id"] == e["id"]), None
        )
    with database.write() as session:
        session.execute(
            insert(Backbone),
            [
                {"hash": BB, "name": "bb", "size_bytes": 10**9, "created_at": t0},
                {"hash": OTHER, "name": "other", "size_bytes": None, "created_at": t0},
            ],
        )
        session.execute(insert(Expert), experts)
        session.execute(insert(Evaluation), evaluations)
    database.experts = experts  # type: ignore[attr-defined]
    database.evaluations = evaluations  # type: ignore[attr-defined]
    try:
        yield database
    finally:
        database.dispose()


def _live(db: Database, backbone: str) -> list[dict[str, Any]]:
    return [e for e in db.experts if e["backbone_hash"] == backbone and not e["yanked"]]  # type: ignore[attr-defined]


@pytest.mark.parametrize("max_points", [10, 37, 1000])
def test_sql_time_buckets_are_the_python_buckets(db: Database, max_points: int) -> None:
    live = _live(db, BB)
    expected = steps_from_uploads([(e["created_at"], e["size_bytes"]) for e in live], max_points)
    with db.read() as session:
        got = overview.upload_steps(session, backbone_hash=BB, expert_count=len(live), max_points=max_points)
    assert [(s.uploads, s.added) for s in got] == [(s.uploads, s.added) for s in expected]
    for g, e in zip(got, expected, strict=True):
        assert abs((g.end - e.end).total_seconds()) < 0.002
    assert sum(s.added for s in got) == sum(e["size_bytes"] for e in live)


def test_what_if_candidates_choose_what_the_api_shape_chooses(db: Database) -> None:
    with db.read() as session:
        candidates = overview.whatif_candidates(session, backbone_hash=BB)
        api = [
            ExpertPublic.model_validate(row).model_dump(mode="json")
            for row in session.query(Expert).filter(Expert.backbone_hash == BB, Expert.yanked.is_(False))
        ]
        for budget_bytes in (0, 50_000, 400_000, 2_000_000, 10**9):
            expected = [e["id"] for e in select_for_budget(api, budget_bytes)]
            assert [c["id"] for c in select_for_budget(candidates, budget_bytes)] == expected, budget_bytes
            # The page's answer (from the cached per-task bests) is the rule on the full list.
            assert list(overview.what_if(session, backbone_hash=BB, budget_bytes=budget_bytes).selected_ids) == expected
        w = overview.what_if(session, backbone_hash=BB, budget_bytes=400_000)
    assert w.bytes_used <= 400_000 and w.tasks_fit == len(w.selected_ids)
    assert w.tasks_total == len({e["normalized_instruction"] for e in _live(db, BB)})
    assert {r.instruction for r in w.selected} <= {e["task_instruction"] for e in _live(db, BB)}, (
        "shown as given, not normalized"
    )


def _latest_base(db: Database, expert_id: int) -> float | None:
    evs = [ev for ev in db.evaluations if ev["expert_id"] == expert_id]  # type: ignore[attr-defined]
    return base_success.base_success_of(evs[-1]["details"]) if evs else None


@pytest.mark.parametrize(
    "sort", ["base", "gain", "success", "size", "instruction", "created", "rank", "version", "backbone"]
)
@pytest.mark.parametrize("order", ["asc", "desc"])
def test_table_sorts_every_column_in_the_database(db: Database, sort: str, order: str) -> None:
    state = TableState.from_query({"sort": sort, "order": order, "per_page": "200", "include_yanked": "1"})
    with db.read() as session:
        first = experts_table.experts_page(session, state=state)
        second = experts_table.experts_page(session, state=TableState.from_query({**state.query(), "page": "2"}))
    rows = [*first.rows, *second.rows]
    assert first.total == N and len(rows) == N
    assert len({r.id for r in rows}) == N, "pages neither overlap nor skip"
    for r in rows:
        assert r.base_success_rate == _latest_base(db, r.id), "base success is the latest evaluation's"
    key = {
        "base": lambda r: r.base_success_rate,
        "gain": lambda r: r.gain,
        "success": lambda r: r.success_rate,
        "size": lambda r: r.size_bytes,
        "rank": lambda r: r.rank,
        "version": lambda r: r.version,
        "created": lambda r: r.created_at,
        "backbone": lambda r: r.backbone_name,
        "instruction": lambda r: next(e["normalized_instruction"] for e in db.experts if e["id"] == r.id),  # type: ignore[attr-defined]
    }[sort]
    values = [key(r) for r in rows]
    known = [v for v in values if v is not None]
    assert values[: len(known)] == known, "missing values sort last"
    assert known == sorted(known, reverse=order == "desc")


def test_filters_and_change_token(db: Database) -> None:
    with db.read() as session:
        page = experts_table.experts_page(session, state=TableState.from_query({"q": "OBJECT 7", "per_page": "200"}))
        assert page.rows and all("object 7" in r.task_instruction.lower() for r in page.rows)
        strong = experts_table.experts_page(
            session, state=TableState.from_query({"min_success": "80", "per_page": "200"})
        )
        assert all(r.success_rate is not None and r.success_rate >= 0.8 for r in strong.rows)
        token = freshness.change_token(session)
        assert token == freshness.change_token(session)
    with db.write() as session:
        session.get(Backbone, BB).budget_bytes = 123  # type: ignore[union-attr]
    with db.read() as session:
        assert freshness.change_token(session) != token


def test_overview_reads_the_stats_functions(db: Database, tmp_path: Path) -> None:
    from registry import crud

    with db.read() as session:
        ov = overview.overview(session, default_budget_bytes=10**6)
        stats = crud.library_stats(session, default_budget_bytes=10**6)
    assert ov.stats == stats
    (card,) = [b for b in ov.backbones if b.hash == BB]
    (usage,) = [u for u in stats.backbones if u.hash == BB]
    assert card.experts == usage.expert_count == len(_live(db, BB))
    assert card.more_fit == usage.experts_that_fit and card.full_bytes == usage.full_checkpoint_bytes
    assert card.chart.points[-1].raw == usage.total_bytes
    (other,) = [b for b in ov.backbones if b.hash == OTHER]
    assert other.full_bytes is None, "backbone size unknown"
