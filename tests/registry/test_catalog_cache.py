"""The catalog generation (migration 0006) and the ``GET /experts`` pages kept under it.

What must hold: a page served from the cache is the page the database gives at that moment.
So every write, by any path, moves the generation (triggers, checked per table and statement
kind on both backends); a replica serves a change another replica made as soon as it is
committed; the cache's bytes equal the schema's own serialization; and the control: with the
triggers dropped, the same test sees a stale page, so it is the triggers that keep pages right.
"""

from __future__ import annotations

import asyncio
import json
import random
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select, text

from manager.format import ExpertMetadata
from registry import crud, migrate
from registry.catalog_cache import GenerationReader, ListCacheMiddleware, Page, PageCache, read_generation
from registry.db import Database
from registry.models import Expert
from registry.schemas import BackboneCreate, EvaluationCreate, ExpertList, ExpertPublic, expert_page_json
from registry.settings import Settings
from tests.registry.conftest import BACKENDS
from tests.support.factories import fake_backbone_hash, make_expert_file
from tests.support.server import LiveRegistry, TempPostgresDatabase, postgres_available


@pytest.fixture(params=BACKENDS)
def fresh_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'gen.db'}"
        return
    if not postgres_available():
        pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL (start it: scripts/services.sh)")
    with TempPostgresDatabase() as url:
        yield url


def _generation(db: Database) -> int:
    with db.read() as session:
        g = read_generation(session)
    assert g is not None
    return g


def test_every_write_to_the_catalog_moves_the_generation(fresh_url: str) -> None:
    """Each of INSERT, UPDATE, DELETE on each of the four tables, through crud and as plain SQL."""
    migrate.upgrade(fresh_url)
    db = Database(Settings(database_url=fresh_url))
    try:
        steps: list[tuple[str, Any]] = []
        h = fake_backbone_hash("gen")

        def backbone_insert(s: Any) -> None:
            crud.create_backbone(s, data=BackboneCreate.model_validate({"hash": h, "name": "b"}))

        def expert_insert(s: Any) -> None:  # experts and expert_tags
            meta = ExpertMetadata(
                task_instruction="open the drawer",
                backbone_hash=h,
                rank=4,
                alpha=8.0,
                target_modules=("q_proj",),
                dtype="float32",
                tags=("sim",),
            )
            crud.create_expert(s, metadata=meta, name="e", sha256="a" * 64, size_bytes=10, uploader="t")

        def evaluation_insert(s: Any) -> None:
            expert_id = s.scalar(select(Expert.id))
            crud.create_evaluation(
                s,
                expert_id=expert_id,
                data=EvaluationCreate(suite="s", task="t", episodes=2, successes=1),
                job_id="j1",
                uploader="t",
            )

        steps += [
            ("backbones INSERT", backbone_insert),
            ("experts+tags INSERT", expert_insert),
            ("evaluations INSERT", evaluation_insert),
        ]
        for sql in (
            "UPDATE backbones SET budget_bytes = 5",
            "UPDATE experts SET name = 'renamed'",
            "UPDATE expert_tags SET yanked = yanked",
            "UPDATE evaluations SET suite = 'other'",
            "DELETE FROM evaluations",
            "DELETE FROM expert_tags",
            "DELETE FROM experts",
            "DELETE FROM backbones",
        ):
            steps.append((sql, lambda s, sql=sql: s.execute(text(sql))))
        seen = [_generation(db)]
        for label, step in steps:
            with db.write() as session:
                step(session)
            seen.append(_generation(db))
            assert seen[-1] > seen[-2], f"{label} did not move the generation ({seen})"
        # Many statements in one transaction (a bulk load): it moves, and on PostgreSQL by one (bumped once).
        g0 = seen[-1]
        with db.write() as session:
            for i in range(300):
                session.execute(
                    text("INSERT INTO backbones (hash, name, created_at) VALUES (:h, 'bulk', :t)"),
                    {"h": f"{i:064x}", "t": "2026-01-01 00:00:00"},
                )
        seen.append(_generation(db))
        assert seen[-1] > g0
        if db.dialect == "postgresql":
            assert seen[-1] == g0 + 1
        # A read moves nothing.
        with db.read() as session:
            session.execute(select(Expert.id)).all()
        assert _generation(db) == seen[-1]
        # A rolled-back write leaves it where it was.
        with pytest.raises(RuntimeError), db.write() as session:
            session.execute(text("UPDATE backbones SET name = 'x'"))
            raise RuntimeError("roll back")
        assert _generation(db) == seen[-1]
    finally:
        db.dispose()


def test_page_bytes_equal_the_schema_serialization(fresh_url: str) -> None:
    """expert_page_json skips validation; its bytes must be ExpertList's own, for every kind of value."""
    migrate.upgrade(fresh_url)
    db = Database(Settings(database_url=fresh_url))
    rng = random.Random(3)
    h = fake_backbone_hash("json")
    try:
        with db.write() as session:
            crud.create_backbone(session, data=BackboneCreate.model_validate({"hash": h, "name": "b"}))
            for i in range(30):
                meta = ExpertMetadata(
                    task_instruction=f'Stack the «bowl» {i} — ünïcode "quoted" \\ back',
                    backbone_hash=h,
                    rank=rng.choice((4, 16)),
                    alpha=rng.choice((8.0, 32.0, 0.1)),
                    target_modules=("q_proj", "v_proj")[: 1 + i % 2],
                    dtype="bfloat16",
                    tags=tuple(rng.sample(["sim", "real", "r16"], i % 3)),
                    modules_to_save=("lm_head",) if i % 4 == 0 else (),
                )
                e = crud.create_expert(
                    session,
                    metadata=meta,
                    name=f"n{i}",
                    sha256=f"{i:064x}",
                    size_bytes=10**9 + i,
                    uploader=None if i % 5 == 0 else "ünï",
                )
                if i % 3 == 0:
                    e.success_rate = rng.random()
        with db.write() as session:
            for expert_id in (2, 7):
                crud.yank_expert(session, expert_id=expert_id)
        filters = crud.ExpertFilters(backbone_hash=h, include_yanked=True)
        for sort, limit in (("-created_at", 7), ("success_rate", 30), ("name", 500)):
            with db.read() as session:
                rows, count, nxt = crud.list_expert_rows(session, filters=filters, sort=sort, limit=limit)
                orm, count2, nxt2 = crud.list_experts(session, filters=filters, sort=sort, limit=limit)
                expected = ExpertList(data=[ExpertPublic.model_validate(o) for o in orm], count=count2, next=nxt2)
            assert (count, nxt) == (count2, nxt2)
            assert expert_page_json(rows, count, nxt) == expected.model_dump_json().encode()
    finally:
        db.dispose()


def test_page_cache_keeps_one_generation_within_its_bound() -> None:
    cache = PageCache(max_bytes=3 * (1000 + 200))
    pages = {k: Page.of(bytes([k]) * 1000) for k in range(5)}
    for k in range(3):
        cache.put_page(7, k, pages[k])
    assert cache.page(7, 0) == pages[0]  # 0 is now the most recently used
    cache.put_page(7, 3, pages[3])  # over the bound: the least recently used (1) goes
    assert cache.page(7, 1) is None and cache.page(7, 0) == pages[0] and cache.page(7, 3) == pages[3]
    assert cache.page(6, 0) is None  # another generation never answers
    cache.put_page(6, 4, pages[4])  # an older generation's page (a slow request) is not kept
    assert cache.page(7, 4) is None and cache.page(6, 4) is None
    cache.put_count(7, "f", 11)
    cache.put_page(8, 4, pages[4])  # a newer generation empties the cache
    assert cache.page(7, 0) is None and cache.count(7, "f") is None and cache.page(8, 4) == pages[4]
    assert PageCache(max_bytes=100).put_page(1, 0, pages[0]) is None  # bigger than the bound: not kept
    assert Page.of(b"x").etag == Page.of(b"x").etag != Page.of(b"y").etag


@pytest.mark.postgres
def test_generation_reads_on_postgresql_are_batched_and_never_older_than_the_request() -> None:
    """200 concurrent reads while another connection commits new generations: each answer is at least
    the generation committed before that read was asked for, and the reads share round trips."""
    if not postgres_available():
        pytest.skip("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL (start it: scripts/services.sh)")
    with TempPostgresDatabase() as url:
        migrate.upgrade(url)
        db = Database(Settings(database_url=url))
        reader = GenerationReader(url)
        queries = 0
        real = reader._pg_read

        async def counted() -> int | None:
            nonlocal queries
            queries += 1
            return await real()

        reader._pg_read = counted  # type: ignore[method-assign]

        async def run() -> list[tuple[int, int | None]]:
            out: list[tuple[int, int | None]] = []

            async def one() -> None:
                floor = await asyncio.to_thread(_generation, db)  # committed before this read is asked for
                out.append((floor, await reader.current()))

            async def writer() -> None:
                for _ in range(20):
                    await asyncio.to_thread(_bump, db)

            await asyncio.gather(writer(), *(one() for _ in range(200)))
            await reader.aclose()
            return out

        try:
            results = asyncio.run(run())
        finally:
            db.dispose()
        assert len(results) == 200
        assert all(got is not None and got >= floor for floor, got in results), [
            r for r in results if r[1] is None or r[1] < r[0]
        ][:5]
        assert queries < 200, queries


def _bump(db: Database) -> None:
    with db.write() as session:
        session.execute(text("UPDATE backbones SET name = name"))  # no rows yet: the statement trigger fires anyway


# --------------------------------------------------------------------------- two replicas, one catalog
@pytest.fixture(scope="module", params=BACKENDS)
def replicas(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[LiveRegistry, LiveRegistry, str]]:
    """Two ``coral serve`` processes on one catalog (SQLite: one file; PostgreSQL: one database)."""
    root = tmp_path_factory.mktemp(f"replicas-{request.param}")
    with TempPostgresDatabase() if request.param == "postgres" else _nothing() as url:
        if request.param == "postgres" and not postgres_available():
            pytest.skip("PostgreSQL is not reachable")
        data = root / "data"
        with LiveRegistry(data, database_url=url) as a, LiveRegistry(data, database_url=url) as b:
            yield a, b, url or f"sqlite:///{data / 'coral.db'}"


class _nothing:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def _list(reg: LiveRegistry, params: dict[str, Any], **headers: str) -> httpx.Response:
    r = httpx.get(f"{reg.api}/experts", params=params, headers=headers, timeout=30)
    assert r.status_code in (200, 304), r.text
    return r


def test_a_replica_serves_what_another_committed_at_once(
    replicas: tuple[LiveRegistry, LiveRegistry, str], tmp_path: Path
) -> None:
    a, b, url = replicas
    admin = b.headers(b.token("admin"))
    writer = b.headers(b.token("write"))
    backbone = fake_backbone_hash(f"replicas-{uuid.uuid4().hex}")
    assert (
        httpx.post(f"{b.api}/backbones", json={"hash": backbone, "name": "vla"}, headers=admin, timeout=30).status_code
        == 201
    )
    task = f"close the top drawer {uuid.uuid4().hex[:8]}"
    queries = [
        {"backbone_hash": backbone},
        {"backbone_hash": backbone, "instruction": task.upper() + "."},
        {"backbone_hash": backbone, "sort": "-success_rate", "limit": 1},
    ]

    def pages() -> list[dict[str, Any]]:
        out = []
        for q in queries:
            first, again = _list(a, q), _list(a, q)  # the second is served from the cache
            assert first.content == again.content and first.headers["etag"] == again.headers["etag"]
            assert _list(a, q, **{"If-None-Match": first.headers["etag"]}).status_code == 304
            out.append(first.json() | {"etag": first.headers["etag"]})
        return out

    before = pages()
    assert [p["count"] for p in before] == [0, 0, 0]
    ids = []
    for v in range(2):  # uploads through b
        path = make_expert_file(tmp_path / f"e{v}.safetensors", instruction=task, backbone_hash=backbone, seed=v)
        with open(path, "rb") as fh:
            r = httpx.post(f"{b.api}/experts", files={"file": ("e.safetensors", fh)}, headers=writer, timeout=60)
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    after_upload = pages()
    assert [p["count"] for p in after_upload] == [2, 2, 2]
    assert all(x["etag"] != y["etag"] for x, y in zip(before, after_upload, strict=True))
    # An evaluation through b: a's pages carry its success rate.
    r = httpx.post(
        f"{b.api}/experts/{ids[0]}/evaluations",
        json={"suite": "s", "task": "t", "episodes": 4, "successes": 3},
        headers=writer,
        timeout=30,
    )
    assert r.status_code == 201, r.text
    evaluated = pages()
    assert evaluated[2]["data"][0]["id"] == ids[0] and evaluated[2]["data"][0]["success_rate"] == 0.75
    # A yank through b.
    assert httpx.delete(f"{b.api}/experts/{ids[1]}", headers=admin, timeout=30).status_code == 200
    assert [p["count"] for p in pages()] == [1, 1, 1]
    # A plain SQL update by another program, bypassing both servers.
    db = Database(Settings(database_url=url))
    try:
        with db.write() as session:
            session.execute(text("UPDATE experts SET name = 'renamed by hand' WHERE id = :i"), {"i": ids[0]})
        assert pages()[0]["data"][0]["name"] == "renamed by hand"
        # The control: without the triggers the same change is not seen; the cache would serve a stale page.
        with db.write() as session:
            _drop_triggers(session, db.dialect)
        stale = pages()[0]
        with db.write() as session:
            session.execute(text("UPDATE experts SET name = 'renamed again' WHERE id = :i"), {"i": ids[0]})
        assert pages()[0]["data"][0]["name"] == stale["data"][0]["name"] == "renamed by hand"
    finally:
        with db.write() as session:
            _create_triggers(session, db.dialect)
        db.dispose()
    assert pages()[0]["data"][0]["name"] == "renamed by hand"  # still the cached page: no write since the triggers
    with Database(Settings(database_url=url)).write() as session:
        session.execute(text("UPDATE experts SET name = 'renamed again' WHERE id = :i"), {"i": ids[0]})
    assert pages()[0]["data"][0]["name"] == "renamed again"


TRIGGER_TABLES = ("experts", "expert_tags", "evaluations", "backbones")


def _drop_triggers(session: Any, dialect: str) -> None:
    for table in TRIGGER_TABLES:
        if dialect == "postgresql":
            session.execute(text(f"DROP TRIGGER coral_generation_{table} ON {table}"))
        else:
            for event in ("insert", "update", "delete"):
                session.execute(text(f"DROP TRIGGER coral_generation_{table}_{event}"))


def _create_triggers(session: Any, dialect: str) -> None:
    bump = "UPDATE catalog_state SET generation = generation + 1 WHERE id = 1"
    for table in TRIGGER_TABLES:
        if dialect == "postgresql":
            session.execute(text(f"DROP TRIGGER IF EXISTS coral_generation_{table} ON {table}"))
            session.execute(
                text(
                    f"CREATE TRIGGER coral_generation_{table} AFTER INSERT OR UPDATE OR DELETE OR TRUNCATE "
                    f"ON {table} FOR EACH STATEMENT EXECUTE FUNCTION coral_bump_generation()"
                )
            )
        else:
            for event in ("insert", "update", "delete"):
                session.execute(text(f"DROP TRIGGER IF EXISTS coral_generation_{table}_{event}"))
                session.execute(
                    text(
                        f"CREATE TRIGGER coral_generation_{table}_{event} AFTER {event.upper()} ON {table} "
                        f"BEGIN {bump}; END"
                    )
                )


def test_cache_off_serves_the_same_pages(tmp_path: Path) -> None:
    """CORAL_LIST_CACHE_BYTES=0: every request reads the database; the same bytes and ETag."""
    with LiveRegistry(tmp_path / "on") as on:
        token = on.headers(on.token("admin"))
        backbone = fake_backbone_hash("off")
        assert (
            httpx.post(
                f"{on.api}/backbones", json={"hash": backbone, "name": "vla"}, headers=token, timeout=30
            ).status_code
            == 201
        )
        path = make_expert_file(tmp_path / "e.safetensors", instruction="wipe the table", backbone_hash=backbone)
        with open(path, "rb") as fh:
            assert (
                httpx.post(f"{on.api}/experts", files={"file": ("e", fh)}, headers=token, timeout=60).status_code == 201
            )
        cached = _list(on, {"backbone_hash": backbone})
        cached = _list(on, {"backbone_hash": backbone})
    with LiveRegistry(tmp_path / "on", env={"CORAL_LIST_CACHE_BYTES": "0"}) as off:
        fresh = _list(off, {"backbone_hash": backbone})
    assert fresh.content == cached.content and fresh.headers["etag"] == cached.headers["etag"]
    assert json.loads(fresh.content)["count"] == 1


def test_early_answers_only_where_nothing_is_checked_per_caller(tmp_path: Path) -> None:
    """A query string answered once is then answered before routing (``hit-early``), but never when a
    token is sent (it must be checked: a bad one is a 401) or reads need a token."""
    with LiveRegistry(tmp_path / "d") as reg:
        admin = reg.headers(reg.token("admin"))
        backbone = fake_backbone_hash("early")
        assert (
            httpx.post(
                f"{reg.api}/backbones", json={"hash": backbone, "name": "v"}, headers=admin, timeout=30
            ).status_code
            == 201
        )
        q = {"backbone_hash": backbone, "limit": 3}
        served = [_list(reg, q).headers["x-coral-cache"] for _ in range(3)]
        assert served == ["miss", "hit-early", "hit-early"], served
        assert _list(reg, {**q, "limit": "3 "}).status_code == 200  # another string of the same query: the route
        r = httpx.get(f"{reg.api}/experts", params=q, headers={"Authorization": "Bearer not-a-token"}, timeout=30)
        assert r.status_code == 401, r.text
        r = httpx.get(f"{reg.api}/experts", params=q, headers=admin, timeout=30)
        assert r.status_code == 200 and r.headers["x-coral-cache"] == "hit", r.headers
        etag = r.headers["etag"]
        assert httpx.get(f"{reg.api}/experts", params=q, headers={"If-None-Match": etag}, timeout=30).status_code == 304
        bad = httpx.get(f"{reg.api}/experts", params={**q, "limit": 0}, timeout=30)
        assert (
            bad.status_code == 422
            and httpx.get(f"{reg.api}/experts", params={**q, "limit": 0}, timeout=30).status_code == 422
        )
    with LiveRegistry(tmp_path / "d", env={"CORAL_REQUIRE_READ_TOKEN": "1"}) as strict:
        reader = strict.headers(strict.token("read"))
        for _ in range(2):
            assert httpx.get(f"{strict.api}/experts", params=q, headers=reader, timeout=30).status_code == 200
        r = httpx.get(f"{strict.api}/experts", params=q, timeout=30)
        assert r.status_code == 401, r.text


def _dependencies(dependant: Any) -> Iterator[Any]:
    for sub in dependant.dependencies:
        yield sub
        yield from _dependencies(sub)


def test_list_cache_middleware_knows_every_check_of_the_route() -> None:
    """The middleware answers before the route runs, so it must know everything the route checks.

    A dependency or header parameter added to ``GET /experts`` (a per-caller quota, a tenant
    header...) and not named in ``ListCacheMiddleware`` would be skipped for cached pages: this
    fails until the middleware says how it honours it.
    """
    from fastapi.routing import APIRoute

    from registry.api.routes import experts

    route = next(r for r in experts.router.routes if isinstance(r, APIRoute) and r.name == "list_experts")
    deps = list(_dependencies(route.dependant))
    names = {getattr(d.call, "__name__", type(d.call).__name__) for d in deps}
    assert names == set(ListCacheMiddleware.ROUTE_DEPENDENCIES), (
        f"GET /experts depends on {sorted(names)}; ListCacheMiddleware.ROUTE_DEPENDENCIES names "
        f"{sorted(ListCacheMiddleware.ROUTE_DEPENDENCIES)}: say there how the middleware honours each"
    )
    headers = {p.alias.lower().encode() for d in [route.dependant, *deps] for p in (*d.header_params, *d.cookie_params)}
    assert headers <= set(ListCacheMiddleware.HEADERS), headers


def test_early_answers_carry_cors_headers(tmp_path: Path) -> None:
    """CORS runs outside the middleware: a browser dashboard on another origin gets cached pages too."""
    origin = "http://dashboard.example"
    with LiveRegistry(tmp_path / "d", env={"CORAL_CORS_ORIGINS": origin}) as reg:
        q = {"limit": 2}
        served = [_list(reg, q, Origin=origin) for _ in range(2)]
        assert [r.headers["x-coral-cache"] for r in served] == ["miss", "hit-early"]
        assert all(r.headers.get("access-control-allow-origin") == origin for r in served), served[1].headers
