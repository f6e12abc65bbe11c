"""Robots watching a channel: one registry process holds thousands of long polls on its event loop.

``GET /api/v1/backbones/{hash}/channels/{name}?wait=S`` with ``If-None-Match: <ETag>`` answers at once
when the channel's state differs from what the robot has, else waits up to ``S`` seconds for it to
change (then 304). A waiting request holds no thread and no database connection: it waits on an
:class:`asyncio.Event` of this process's :class:`ChannelWatchHub`.

How a move reaches the waiters::

    promotion commits ──► triggers move channel_state.generation (migration 0007), in its transaction
    │                     (the same for `set`, rollback, a gate change, a purge nulling a pointer)
    ├─ this process: the route pokes the hub ──► it reads the generation at once
    └─ other processes/replicas: their hub reads the generation every POLL_SECONDS while anyone waits
    ──► new generation: every waiter wakes; each (backbone, channel) state is computed once per
        generation in a worker thread (one read transaction: generation, then rows) and its bytes
        shared by all its waiters; those whose ETag it no longer matches are answered 200

So a fleet costs one small query per POLL_SECONDS per registry process, not one per robot; an
evaluation or an upload (the catalog's generation, 0006) wakes nobody. The state body holds only
what never changes between moves (``registry.schemas.ExpertRef``), so its ETag (sha256 of the
bytes) moves exactly when the channel does.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from starlette.concurrency import run_in_threadpool

from registry.db import Database

log = logging.getLogger("registry.channel_watch")

GENERATION_SQL = "SELECT generation FROM channel_state WHERE id = 1"
#: How often a process with waiters reads the generation (moves made by other processes arrive this late at most).
POLL_SECONDS = 0.5
#: The longest wait a request may ask for (below the 60 s read timeout of common proxies).
MAX_WAIT_SECONDS = 60.0

Key = tuple[str, str]  # (backbone_hash, channel name)


@dataclass(frozen=True)
class StatePage:
    generation: int
    body: bytes
    etag: str

    @classmethod
    def of(cls, generation: int, body: bytes) -> StatePage:
        return cls(generation, body, '"' + hashlib.sha256(body).hexdigest()[:32] + '"')


def read_generation(session: object) -> int:
    from sqlalchemy.orm import Session

    assert isinstance(session, Session)
    value = session.connection().exec_driver_sql(GENERATION_SQL).scalar()
    return int(value or 0)


class ChannelWatchHub:
    """Per process: the last channel generation seen, the states computed at it, and the waiters."""

    def __init__(
        self, db: Database, build: Callable[[object, str, str], bytes], *, poll_seconds: float = POLL_SECONDS
    ) -> None:
        #: ``build(session, backbone_hash, name) -> body bytes`` (raises for an unknown backbone).
        self._build = build
        self.db = db
        self.poll_seconds = poll_seconds
        self.generation: int | None = None
        self._changed = asyncio.Event()
        self._poke = asyncio.Event()
        self._states: dict[Key, StatePage] = {}
        self._computing: dict[Key, asyncio.Task[StatePage]] = {}
        self._generation_waiters: list[asyncio.Future[int | None]] = []
        self._reading = False
        self._poller: asyncio.Task[None] | None = None
        self.waiting = 0
        self.wakeups = 0

    # ------------------------------------------------------------------ states
    def _compute(self, key: Key, known: StatePage | None) -> StatePage:
        with self.db.read() as session:
            generation = read_generation(session)
            if known is not None and known.generation == generation:
                return known
            return StatePage.of(generation, self._build(session, *key))

    async def _computed(self, key: Key) -> StatePage:
        try:
            page = await run_in_threadpool(self._compute, key, self._states.get(key))
        finally:
            self._computing.pop(key, None)
        current = self._states.get(key)
        if current is None or page.generation >= current.generation:
            self._states[key] = page
        self._seen(page.generation)
        return page

    async def state(self, key: Key, *, fresh: bool = True) -> StatePage:
        """The state at least as new as the generation now (``fresh``: read from the database after this call
        began; else the generation this hub last saw, which it polls while anyone waits).

        However many requests ask at once, the generation is read once per batch and each (backbone, channel)
        state is computed once per generation: a fleet re-polling after a move costs a few queries, not one each.
        """
        floor = await self.fresh_generation() if fresh else self.generation
        while True:
            known = self._states.get(key)
            if known is not None and floor is not None and known.generation >= floor:
                return known
            pending = self._computing.get(key)
            if pending is None:
                pending = asyncio.get_running_loop().create_task(self._computed(key))
                self._computing[key] = pending
            page = await asyncio.shield(pending)
            if floor is None or page.generation >= floor:
                return page

    async def fresh_generation(self) -> int | None:
        """The generation read by a query that starts after this call (batched: callers that arrive while a read
        is in flight share the next one)."""
        fut: asyncio.Future[int | None] = asyncio.get_running_loop().create_future()
        self._generation_waiters.append(fut)
        if not self._reading:
            self._reading = True  # before the task runs: the next caller must not start a second one
            asyncio.get_running_loop().create_task(self._read_batches())
        return await fut

    async def _read_batches(self) -> None:
        try:
            while self._generation_waiters:
                batch, self._generation_waiters = self._generation_waiters, []
                generation = await run_in_threadpool(self._read)
                if generation is not None:
                    self._seen(generation)
                for fut in batch:
                    if not fut.done():
                        fut.set_result(generation)
        finally:
            self._reading = False

    def _seen(self, generation: int) -> None:
        if self.generation is None or generation > self.generation:
            first = self.generation is None
            self.generation = generation
            if not first:
                self._wake()

    def _wake(self) -> None:
        self.wakeups += 1
        event, self._changed = self._changed, asyncio.Event()
        event.set()

    # ------------------------------------------------------------------ waiting
    async def wait(self, key: Key, etag: str | None, timeout: float) -> StatePage | None:
        """The state once its ETag differs from ``etag`` (at once if it already does); None after ``timeout``."""
        deadline = time.monotonic() + timeout
        self.waiting += 1
        self._ensure_poller()
        try:
            fresh = True
            while True:
                changed = self._changed  # taken before reading the state: a move in between sets this very event
                page = await self.state(key, fresh=fresh)
                fresh = False
                if page.etag != etag:
                    return page
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                try:
                    await asyncio.wait_for(changed.wait(), left)
                except asyncio.TimeoutError:
                    return None
        finally:
            self.waiting -= 1

    def poke(self) -> None:
        """Something in this process moved a channel: read the generation now rather than at the next poll."""
        self._poke.set()

    async def refresh(self) -> None:
        """Read the generation now (after a local write), waking the waiters if it moved."""
        await self.fresh_generation()

    def _read(self) -> int | None:
        try:
            with self.db.read() as session:
                return read_generation(session)
        except Exception as exc:  # the next poll tries again; waiters keep what they have
            log.warning("reading the channel generation failed: %s", exc)
            return None

    def _ensure_poller(self) -> None:
        if self._poller is None or self._poller.done():
            self._poller = asyncio.get_running_loop().create_task(self._poll())

    async def _poll(self) -> None:
        while self.waiting > 0:
            try:
                await asyncio.wait_for(self._poke.wait(), self.poll_seconds)
            except asyncio.TimeoutError:
                pass
            self._poke.clear()
            await self.refresh()
