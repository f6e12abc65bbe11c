"""Pages of ``GET /experts`` kept per catalog generation, and the generation read without a thread.

Why: at 100,000 experts a filtered first page or a cursor page spent most of its time counting the
~40,000 matches again for every request (``benchmarks/lookup_scale.py``), and every lookup paid a
worker-thread hop, an ORM session and pydantic validation, though the catalog changes far less often
than robots read it. The database says when it changed: ``catalog_state.generation``, moved by
triggers on every write (migration 0006, :class:`registry.models.CatalogState`).

How a lookup runs (``registry.api.routes.experts.list_experts``)::

    request ──► generation g, read on the event loop (GenerationReader: SQLite directly,
    │           PostgreSQL on one async connection, batched; None if it cannot say)
    ├─ the same query string already answered at g, no Authorization header, reads open:
    │     answered before routing (``ListCacheMiddleware``): no validation, no dependencies;
    │     the string was validated when the route first answered it
    ├─ PageCache has (g, query) ──► its bytes (and ETag); If-None-Match ──► 304
    └─ else, in a worker thread, one read transaction:
           generation g' (>= g) first ──► rows (SQLAlchemy Core, no ORM objects) ──► count
           (PageCache keeps counts per (g', filters): later pages and other sorts skip it)
           ──► JSON bytes ──► PageCache under (g', query)

Why it is exact: a reader that reads generation g' and then the rows in one snapshot (SQLite) or
the generation first and the rows after (PostgreSQL READ COMMITTED) got rows at least as new as
g'. A write moves the generation in its own transaction, so no page computed before it is served
after it commits: every later request reads a newer generation and misses. The cache holds one
generation at a time; the first page of a newer one empties it. Bounded by ``CORAL_LIST_CACHE_BYTES``
per worker process (least recently used out first); 0 turns it off.

The ETag of a page is the sha256 of its bytes (strong: the same generation and query give the same
bytes on every worker and replica).
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import sqlite3
import threading
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

from cachetools import LRUCache
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

log = logging.getLogger("registry.catalog_cache")

GENERATION_SQL = "SELECT generation FROM catalog_state WHERE id = 1"
#: A generation read that takes longer than this is given up (the request then reads it in its thread).
READ_TIMEOUT_SECONDS = 2.0
PAGE_OVERHEAD = 200


#: Where ``ListCacheMiddleware`` leaves the generation it read for a request it could not answer, so the
#: route does not read it again (read at the request's arrival either way).
SCOPE_KEY = "coral.catalog_generation"


def read_generation(session: Session) -> int | None:
    """The generation inside ``session``'s transaction (None if its row is missing; the table must exist,
    as it does from migration 0006 on)."""
    # On the session's connection, not through the ORM: a third of the cost, and the same transaction.
    value = session.connection().exec_driver_sql(GENERATION_SQL).scalar()
    return None if value is None else int(value)


@dataclass(frozen=True)
class Page:
    body: bytes
    etag: str

    @classmethod
    def of(cls, body: bytes) -> Page:
        return cls(body, '"' + hashlib.sha256(body).hexdigest()[:32] + '"')


class PageCache:
    """One generation's pages (by query) and counts (by filters); thread-safe, bounded in bytes."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._generation: int | None = None
        self._pages: LRUCache[Hashable, Page] = self._new_pages()
        self._counts: dict[Hashable, int] = {}
        #: raw query string -> page key, for queries the route has validated once (the ASGI fast path).
        self._queries: dict[bytes, Hashable] = {}

    def _new_pages(self) -> LRUCache[Hashable, Page]:
        # Bounded in bytes: a page costs its body plus about 200 bytes of key, entry and ETag.
        return LRUCache(maxsize=max(self.max_bytes, 1), getsizeof=lambda page: len(page.body) + PAGE_OVERHEAD)

    def _at(self, generation: int) -> bool:
        """Move to ``generation`` if it is newer (dropping the older one); False if it is older."""
        if self._generation is None or generation > self._generation:
            self._generation = generation
            self._pages = self._new_pages()
            self._counts.clear()
            self._queries.clear()
        return generation == self._generation

    def page(self, generation: int, key: Hashable) -> Page | None:
        with self._lock:
            return self._pages.get(key) if generation == self._generation else None

    def put_page(self, generation: int, key: Hashable, page: Page) -> None:
        if len(page.body) + PAGE_OVERHEAD > self.max_bytes:
            return
        with self._lock:
            if self._at(generation):
                self._pages[key] = page  # least recently used pages out first, past max_bytes

    def remember_query(self, generation: int, query_string: bytes, key: Hashable) -> None:
        """``query_string`` (as sent) was validated by the route and means ``key``."""
        with self._lock:
            if generation == self._generation and key in self._pages and len(self._queries) < 100_000:
                self._queries[query_string] = key

    def page_for_query(self, generation: int, query_string: bytes) -> Page | None:
        """The page of a query string the route has already validated at this generation, else None."""
        with self._lock:
            key = self._queries.get(query_string) if generation == self._generation else None
        return None if key is None else self.page(generation, key)

    def count(self, generation: int, key: Hashable) -> int | None:
        with self._lock:
            return self._counts.get(key) if generation == self._generation else None

    def put_count(self, generation: int, key: Hashable, count: int) -> None:
        with self._lock:
            if self._at(generation):
                if len(self._counts) > 100_000:  # distinct filter sets, not pages: a bound against abuse only
                    self._counts.clear()
                self._counts[key] = count


class GenerationReader:
    """Reads ``catalog_state.generation`` from the event loop, with no worker thread.

    SQLite: a plain query on a connection of its own (WAL: a reader takes no lock a writer holds;
    ``busy_timeout`` 0, so it never sleeps on the loop: if SQLite is busy it answers None).
    PostgreSQL: one autocommit ``psycopg.AsyncConnection`` per worker process. Requests that arrive
    while a read is in flight wait for the *next* read, which starts after they arrived, so every
    request gets a generation at least as new as its own arrival; one round trip then serves them all.

    ``current()`` returns None whenever it cannot say (no such table yet, a connection error, a
    timeout): the caller then takes the path that reads the generation in its own transaction.
    """

    def __init__(self, database_url: str) -> None:
        self.url = make_url(database_url)
        self.backend = self.url.get_backend_name()
        self._sqlite: sqlite3.Connection | None = None
        self._pg: Any = None
        self._waiters: list[asyncio.Future[int | None]] = []
        self._pumping = False
        self._task: asyncio.Task[None] | None = None
        self._closed = False

    # ------------------------------------------------------------------ SQLite
    def _sqlite_read(self) -> int | None:
        if self._sqlite is None:
            path = self.url.database
            if not path or path == ":memory:" or self.url.query.get("mode") == "memory":
                return None
            conn = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA busy_timeout=0")
            self._sqlite = conn
        try:
            row = self._sqlite.execute(GENERATION_SQL).fetchone()
        except sqlite3.Error:
            return None
        return None if row is None else int(row[0])

    # ------------------------------------------------------------------ PostgreSQL
    async def _pg_read(self) -> int | None:
        import psycopg

        if self._pg is None or self._pg.closed:
            conninfo = self.url.set(drivername="postgresql").render_as_string(hide_password=False)
            self._pg = await psycopg.AsyncConnection.connect(conninfo, autocommit=True, connect_timeout=5)
        cur = await self._pg.execute(GENERATION_SQL)
        row = await cur.fetchone()
        return None if row is None else int(row[0])

    async def _pump(self) -> None:
        try:
            while self._waiters:
                batch, self._waiters = self._waiters, []
                try:
                    value: int | None = await asyncio.wait_for(self._pg_read(), READ_TIMEOUT_SECONDS)
                except Exception as exc:
                    log.warning("catalog generation read failed (%s); lookups read it in their transaction", exc)
                    value = None
                    await self._drop_pg()
                for fut in batch:
                    if not fut.done():
                        fut.set_result(value)
        finally:
            self._pumping = False

    async def _drop_pg(self) -> None:
        conn, self._pg = self._pg, None
        if conn is not None:
            try:
                await conn.close()
            except Exception:
                pass

    # ------------------------------------------------------------------ public
    async def current(self) -> int | None:
        if self._closed:
            return None
        if self.backend == "sqlite":
            return self._sqlite_read()
        if self.backend != "postgresql":
            return None
        fut: asyncio.Future[int | None] = asyncio.get_running_loop().create_future()
        self._waiters.append(fut)
        if not self._pumping:
            self._pumping = True  # before the task runs: the next arrival must not start a second one
            self._task = asyncio.get_running_loop().create_task(self._pump())
        return await fut

    async def aclose(self) -> None:
        self._closed = True
        if self._sqlite is not None:
            self._sqlite.close()
            self._sqlite = None
        await self._drop_pg()


def etag_matches(header: str, etag: str) -> bool:
    """``If-None-Match`` against a strong ETag (weak comparison, RFC 9110 13.1.2; ``*`` matches any)."""
    tags = {t.strip() for t in header.split(",")}
    return "*" in tags or etag in tags or f"W/{etag}" in tags


def list_headers(page: Page, served: str) -> list[tuple[bytes, bytes]]:
    # X-Coral-Cache: whether this replica had the page (benchmarks count it; a proxy may ignore it).
    return [(b"etag", page.etag.encode()), (b"cache-control", b"no-cache"), (b"x-coral-cache", served.encode())]


class ListCacheMiddleware:
    """Answers a ``GET /experts`` whose exact query string the route already answered at the current
    generation, from the page cache, before routing: no validation, no thread, no session.

    An ordinary ASGI middleware (``create_app`` adds it inside the head bound and CORS, so neither
    is repeated here). It may answer only where the route would check nothing per caller, which
    :data:`ROUTE_DEPENDENCIES` states for every dependency of the route; the test beside this
    module fails when the route gains one not named there. Anything it does not answer goes on to
    the route, carrying the generation it read (:data:`SCOPE_KEY`), so that is read once.
    """

    #: Every dependency of ``GET /experts`` (by name) and why this middleware may answer before it.
    ROUTE_DEPENDENCIES: dict[str, str] = {
        "get_db": "app state, the same for every caller",
        "get_page_cache": "app state",
        "get_generations": "app state",
        "get_settings": "app state",
        "require_read": "installed only where reads need no token (not with CORAL_REQUIRE_READ_TOKEN)",
        "get_principal": "a request with an Authorization header goes on to the route (a bad token is a 401 there)",
        "HTTPBearer": "reads the Authorization header: as get_principal",
    }
    #: Request headers the route's answer depends on, and what this middleware does with each.
    HEADERS: dict[bytes, str] = {
        b"authorization": "passed on to the route",
        b"if-none-match": "compared with the page's ETag here, as the route does (304)",
    }

    def __init__(self, app: Any, *, path: str) -> None:
        self.app = app
        self.path = path

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and scope["path"] == self.path:
            state = scope["app"].state
            if await self._answer(scope, send, state.page_cache, state.generations):
                return
        await self.app(scope, receive, send)

    @staticmethod
    async def _answer(scope: Any, send: Any, cache: PageCache, generations: GenerationReader) -> bool:
        if not cache.max_bytes:
            return False
        inm = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                return False
            if name == b"if-none-match":
                inm = value.decode("latin-1")
        generation = await generations.current()
        if generation is None:
            return False
        page = cache.page_for_query(generation, scope.get("query_string", b""))
        if page is None:
            scope[SCOPE_KEY] = generation
            return False
        headers = list_headers(page, "hit-early")
        if inm is not None and etag_matches(inm, page.etag):
            await send({"type": "http.response.start", "status": 304, "headers": headers})
            await send({"type": "http.response.body", "body": b""})
            return True
        headers += [(b"content-type", b"application/json"), (b"content-length", str(len(page.body)).encode())]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": page.body})
        return True
