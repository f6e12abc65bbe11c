"""``create_app(settings)``: the FastAPI application (API under ``/api/v1``, ``/healthz``, OpenAPI at ``/docs``).

The OpenAPI document says what this app, built with these settings, does: reads list
"no token" as an alternative unless ``CORAL_REQUIRE_READ_TOKEN`` (:meth:`RegistryApp.openapi`),
and a 405 lists in ``Allow`` every method of the path (:func:`method_not_allowed`).

Start-up applies the Alembic migrations (locked, so many workers may start at
once; see ``registry.migrate``), then takes the objects that live as long as the
process out of the garbage collector's full passes (:func:`freeze_startup_objects`).
The web dashboard, when the package ``registry.dashboard`` provides it, is mounted
by :func:`include_dashboard`.
"""

from __future__ import annotations

import gc
import importlib
import importlib.util
import logging
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.dependencies.models import Dependant
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, RedirectResponse
from fastapi.routing import APIRoute, iter_route_contexts
from sqlalchemy import inspect
from starlette.routing import BaseRoute, Match
from starlette.types import Receive, Scope, Send

import registry
from registry import migrate
from registry.api import zerocopy
from registry.api.deps import require_read
from registry.api.errors import error_body, install_error_handlers
from registry.api.limits import BodyLimitMiddleware, HeaderLimitMiddleware
from registry.api.responses import COMMON_ERRORS, responses
from registry.api.routes import build_api_router
from registry.api.routes.health import router as health_router
from registry.catalog_cache import GenerationReader, ListCacheMiddleware, PageCache
from registry.db import Database
from registry.schemas import API_PREFIX
from registry.settings import Settings
from registry.store import open_store

log = logging.getLogger("registry")
LIST_PATH = f"{API_PREFIX}/experts"


def include_dashboard(app: FastAPI) -> bool:
    """Mount ``registry.dashboard``'s ``router`` if the package is present.

    The dashboard reads ``app.state.settings`` / ``.db`` / ``.store`` through
    ``registry.api.deps`` and its numbers through ``registry.crud``'s stats
    functions, the same ones ``GET /api/v1/stats`` uses.
    """
    if importlib.util.find_spec("registry.dashboard") is None:
        return False
    try:
        app.include_router(importlib.import_module("registry.dashboard").router)
        return True
    except Exception:
        # A broken dashboard must not take the API (and the robots that depend on it) down.
        log.exception("registry.dashboard failed to load; serving the API without it")
    return False


class RegistryApp(FastAPI):
    """FastAPI plus, at its outermost layer, zero-copy file bodies where the server allows them."""

    zero_copy = True
    stall_seconds = zerocopy.SEND_STALL_SECONDS

    reads_need_token = True  # CORAL_REQUIRE_READ_TOKEN, set by create_app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        # Outermost so that ``send`` is still uvicorn's own (registry.api.zerocopy.offer).
        if self.zero_copy and scope["type"] == "http":
            scope, send = zerocopy.offer(scope, send, stall_seconds=self.stall_seconds)
        await super().__call__(scope, receive, send)

    def openapi(self) -> dict[str, Any]:
        """FastAPI's document, with the security of read operations as this app enforces it.

        FastAPI declares the bearer scheme of every operation whose caller is checked as required.
        Reads take a token only if ``CORAL_REQUIRE_READ_TOKEN``; otherwise their requirement also lists
        the empty alternative ``{}`` (OpenAPI: no credentials), so generated clients make the header
        optional there. A token that is sent is still checked (401 if bad).
        """
        document = super().openapi()  # cached by FastAPI; the edit below is idempotent
        if not self.reads_need_token:
            for path, method in read_operations(self.routes):
                security = document["paths"][path][method].setdefault("security", [])
                if {} not in security:
                    security.append({})
        return document


def _depends_on(dependant: Dependant, call: object) -> bool:
    return any(d.call is call or _depends_on(d, call) for d in dependant.dependencies)


def read_operations(routes: Sequence[BaseRoute]) -> list[tuple[str, str]]:
    """(OpenAPI path, lowercase method) of every documented operation whose caller is checked by
    ``require_read`` (``ReadDep``): found in the routes' own dependencies, so no list can drift."""
    found = []
    for route in iter_route_contexts(routes):
        path, original = route.path_format, route.original_route
        if (
            path
            and isinstance(original, APIRoute)
            and route.include_in_schema
            and _depends_on(original.dependant, require_read)
        ):
            found += [(path, method.lower()) for method in sorted(route.methods or ())]
    return found


def allowed_methods(routes: Sequence[BaseRoute], scope: Scope) -> list[str]:
    """Every method some route serves at this request's path: those that match it but for the method."""
    methods: set[str] = set()
    for route in iter_route_contexts(routes):
        match, _ = route.matches(scope)
        if match is not Match.NONE and route.methods:
            methods |= route.methods
    return sorted(methods)


async def method_not_allowed(request: Request, exc: Exception) -> JSONResponse:
    """405 with ``Allow`` naming every method of the path (RFC 9110).

    Starlette's 405 comes from the one route it tried and names only that route's methods; FastAPI
    makes one route per method, so GET and POST of one path are two routes. Every route of the app
    (``fastapi.routing.iter_route_contexts`` flattens the included routers) is asked whether it
    matches the path (``matches``, the router's own test).
    """
    allow = ", ".join(allowed_methods(request.app.router.routes, request.scope))
    return JSONResponse(
        error_body("method_not_allowed", f"{request.method} is not allowed here; this path answers {allow}"),
        status_code=405,
        headers={"Allow": allow},
    )


def freeze_startup_objects() -> int:
    """Move everything alive once the app is built (modules, routes, schemas, ORM mappers) out of the
    cyclic garbage collector's reach; returns how many objects that is.

    Those ~130,000 objects never die, yet every full collection walked them all: measured in a
    uvicorn worker under ``benchmarks/lookup_scale.py`` (64 clients), a full collection every ~2 s
    took 110-160 ms of CPU with the GIL held, stalling every request of that worker and setting
    the p99. Frozen, a full collection walks only what requests allocate: ~10 ms.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    db = Database(settings)
    store = open_store(settings)

    generations = GenerationReader(settings.database_url)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.migrate_on_start:
            migrate.upgrade(settings.database_url)
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.threads
        if app.state.page_cache.max_bytes and not inspect(db.engine).has_table("catalog_state"):
            # A schema older than 0006 (CORAL_MIGRATE_ON_START=0): no generation, so no page may be kept.
            log.warning(
                "the catalog has no catalog_state table (schema older than 0006): GET /experts pages "
                "are not cached; run `coral db upgrade` to enable the cache"
            )
            app.state.page_cache = PageCache(0)
        freeze_startup_objects()
        yield
        await generations.aclose()
        db.dispose()

    app = RegistryApp(
        title="CORAL Registry",
        version=registry.__version__,
        description="Catalog and content-addressed store of CORAL LoRA experts for frozen VLA backbones.",
        lifespan=lifespan,
    )
    app.zero_copy = settings.zero_copy_downloads
    app.reads_need_token = settings.require_read_token
    app.stall_seconds = settings.download_stall_seconds
    app.state.settings = settings
    app.state.db = db
    app.state.store = store
    app.state.page_cache = PageCache(settings.list_cache_bytes)
    app.state.generations = generations
    install_error_handlers(app)
    # By status code: looked up before the handler of Starlette's HTTPException class.
    app.add_exception_handler(405, method_not_allowed)
    upload_path = f"{API_PREFIX}/experts"
    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=settings.max_json_bytes,
        # The upload streams its own body and enforces CORAL_MAX_UPLOAD_BYTES itself.
        exempt=lambda scope: scope["method"] == "POST" and scope["path"].rstrip("/") == upload_path,
    )
    if not settings.require_read_token:
        # Cached list pages before routing, where the route checks nothing per caller (registry.catalog_cache).
        app.add_middleware(ListCacheMiddleware, path=LIST_PATH)
    # Added after the others, so it runs before them: an oversized head is refused before anything reads it.
    app.add_middleware(HeaderLimitMiddleware, max_bytes=settings.max_http_header_bytes)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "HEAD", "POST", "PUT", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "Range", "If-None-Match"],
            expose_headers=["ETag", "Content-Range", "Content-Length", "Location"],
        )
    # The head bound and the database pool apply to every operation.
    app.include_router(health_router, responses=responses(*COMMON_ERRORS))
    app.include_router(build_api_router(), prefix=API_PREFIX, responses=responses(*COMMON_ERRORS))
    if not include_dashboard(app):

        @app.get("/", include_in_schema=False)
        def root() -> RedirectResponse:
            return RedirectResponse("/docs")

    return app


def create_app_from_env() -> FastAPI:
    """uvicorn factory (``registry.app:create_app_from_env``): settings from ``CORAL_*`` variables."""
    return create_app(Settings())
