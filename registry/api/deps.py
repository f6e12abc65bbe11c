"""FastAPI dependencies as ``Annotated`` aliases (full-stack-fastapi-template style).

* ``SettingsDep``, ``DatabaseDep``, ``StoreDep``, ``PageCacheDep``, ``GenerationDep``: the process-wide
  objects ``create_app`` put on ``app.state`` (the last two: ``registry.catalog_cache``).
* ``SessionDep``: a read session (deferred transaction). ``WriteSessionDep``: a
  session whose transaction takes the write lock up front (``BEGIN IMMEDIATE``
  on SQLite, see ``registry.db``). Routes commit explicitly before answering,
  so a 2xx always means the change is durable. Routers use
  ``SessionReleasingRoute`` so a route's sessions close when it returns.
* ``ReadDep`` / ``WriteDep`` / ``AdminDep``: the caller, checked for the scope.
  Reads are open (``ReadDep`` is then None for anonymous callers) unless
  ``CORAL_REQUIRE_READ_TOKEN=1``. A token that is present but bad is a 401 even
  where none is needed, so a typo never passes silently.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import AsyncIterator, Callable
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.routing import APIRoute
from fastapi.security import HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from registry.auth import Principal, authenticate, require_scope
from registry.catalog_cache import GenerationReader, PageCache
from registry.db import Database
from registry.settings import Settings
from registry.store import BlobStore

#: Declares the scheme in OpenAPI (the "Authorize" button at /docs); parsing is ours.
bearer_scheme = HTTPBearer(auto_error=False, description="A CORAL token: `coral token create --name N --scope S`.")


# The cheap dependencies are `async def` so FastAPI runs them on the event loop
# instead of hopping to the thread pool for each (that hop is most of a lookup's cost).
async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_db(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


async def get_store(request: Request) -> BlobStore:
    store: BlobStore = request.app.state.store
    return store


async def get_page_cache(request: Request) -> PageCache:
    cache: PageCache = request.app.state.page_cache
    return cache


async def get_generations(request: Request) -> GenerationReader:
    reader: GenerationReader = request.app.state.generations
    return reader


SettingsDep = Annotated[Settings, Depends(get_settings)]
PageCacheDep = Annotated[PageCache, Depends(get_page_cache)]
GenerationDep = Annotated[GenerationReader, Depends(get_generations)]
DatabaseDep = Annotated[Database, Depends(get_db)]
StoreDep = Annotated[BlobStore, Depends(get_store)]


async def get_session(db: DatabaseDep) -> AsyncIterator[Session]:
    # Creating a session does no I/O. Closing it is a rollback and a return to the
    # pool (microseconds, never a wait for the pool): cheaper on the loop than a thread hop.
    session = db.read_sessions()
    try:
        yield session
    finally:
        session.close()


async def get_write_session(db: DatabaseDep) -> AsyncIterator[Session]:
    session = db.write_sessions()
    try:
        yield session
    finally:
        session.close()


SessionDep = Annotated[Session, Depends(get_session)]
WriteSessionDep = Annotated[Session, Depends(get_write_session)]


class SessionReleasingRoute(APIRoute):
    """A route whose sync endpoint closes its sessions in its own thread, the moment it returns.

    FastAPI closes a yield dependency only after the response is serialized (scope
    "function") or sent (scope "request"), and it serializes a sync endpoint's
    result on the thread pool. A finished request then kept its pooled connection
    while it queued for a thread, while the threads ran routes waiting for a
    connection: with more requests in flight than threads, every connection ended up
    held that way and requests failed at the pool timeout (PostgreSQL at 200 clients
    in ``benchmarks/load.py``; ``tests/registry/test_pool.py``). Routes therefore
    return schemas built while the session was open, never ORM objects to load later.
    """

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        if not inspect.iscoroutinefunction(endpoint) and not getattr(endpoint, "_coral_releases_sessions", False):
            endpoint = _release_sessions_after(endpoint)
        super().__init__(path, endpoint, **kwargs)


def _release_sessions_after(endpoint: Callable[..., Any]) -> Callable[..., Any]:
    # functools.wraps keeps the signature and (through __wrapped__) the globals FastAPI reads.
    @functools.wraps(endpoint)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return endpoint(*args, **kwargs)
        finally:
            for value in kwargs.values():
                if isinstance(value, Session):
                    value.close()

    run._coral_releases_sessions = True  # type: ignore[attr-defined]
    return run


async def get_principal(
    request: Request, db: DatabaseDep, _: Annotated[object, Depends(bearer_scheme)]
) -> Principal | None:
    header = request.headers.get("authorization")
    if header is None:
        return None

    def check() -> Principal | None:
        # A short session of its own: the token check must not hold a connection for the whole request.
        with db.read() as session:
            return authenticate(session, header)

    return await run_in_threadpool(check)


PrincipalDep = Annotated[Principal | None, Depends(get_principal)]


async def require_read(principal: PrincipalDep, settings: SettingsDep) -> Principal | None:
    if settings.require_read_token:
        return require_scope(principal, "read")
    return principal


async def require_write(principal: PrincipalDep) -> Principal:
    return require_scope(principal, "write")


async def require_admin(principal: PrincipalDep) -> Principal:
    return require_scope(principal, "admin")


ReadDep = Annotated[Principal | None, Depends(require_read)]
WriteDep = Annotated[Principal, Depends(require_write)]
AdminDep = Annotated[Principal, Depends(require_admin)]
