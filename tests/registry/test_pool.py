"""The PostgreSQL connection pool under more concurrent requests than connections.

Two failure modes, both seen under ``benchmarks/load.py`` before they were fixed:

* a finished request kept its connection until its response was sent, while it
  queued for the thread pool to serialize that response; the threads meanwhile
  ran routes waiting for a connection. With more requests than connections every
  connection ended up held that way and requests failed after the pool timeout
  (fixed by closing sessions when the route function returns, ``registry.api.deps``);
* a pool that really stays exhausted answered 500; it is overload, so 503 with
  ``Retry-After`` that a client can back off on.
"""

from __future__ import annotations

import concurrent.futures as cf
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from tests.registry.conftest import Reg, error_of, running_registry
from tests.support.server import TempPostgresDatabase, _libpq_url, postgres_available

pytestmark = pytest.mark.skipif(
    not postgres_available(), reason="PostgreSQL is not reachable (scripts/services.sh starts it)"
)


@contextmanager
def _tiny_pool_registry(root: Path, timeout_s: int) -> Iterator[tuple[Reg, str]]:
    """A PostgreSQL-backed server with two pooled connections and the given pool timeout."""
    env = {"CORAL_DB_POOL_SIZE": "2", "CORAL_DB_MAX_OVERFLOW": "0", "CORAL_DB_POOL_TIMEOUT_SECONDS": str(timeout_s)}
    with TempPostgresDatabase() as url, running_registry("postgres", url, root, env) as r:
        yield r, url


def _wait_for_lock_waiters(url: str, n: int, timeout: float = 30.0) -> None:
    """Until ``n`` server connections of this database wait on a lock (so both pooled ones are taken)."""
    import psycopg

    name = url.rsplit("/", 1)[1]
    deadline = time.monotonic() + timeout
    with psycopg.connect(_libpq_url(url), autocommit=True) as conn:
        while time.monotonic() < deadline:
            row = conn.execute(
                "SELECT count(*) FROM pg_stat_activity WHERE datname = %s AND wait_event_type = 'Lock'", (name,)
            ).fetchone()
            if row is not None and row[0] >= n:
                return
            time.sleep(0.05)
    raise AssertionError(f"{n} requests never blocked on the table lock")


def test_many_more_requests_than_connections_all_succeed(tmp_path: Path) -> None:
    # A long pool timeout: on this shared machine 40 threads queueing for 2 connections can
    # legitimately wait seconds; the deadlock this guards against lasts the whole timeout.
    with _tiny_pool_registry(tmp_path, 20) as (reg, _):
        _many_requests(reg)


def _many_requests(reg: Reg) -> None:
    expert = reg.upload_ok(reg.expert_file())
    paths = ["/experts", f"/experts/{expert['id']}", "/stats", f"/experts/{expert['id']}/evaluations"] * 40
    # 160 requests in flight at once against 2 connections and 40 server threads; with sessions
    # held until the response was sent this deadlocked until the pool timeout (500s).
    with (
        httpx.Client(timeout=60, limits=httpx.Limits(max_connections=200)) as client,
        cf.ThreadPoolExecutor(80) as pool,
    ):
        codes = list(pool.map(lambda p: client.get(reg.api + p).status_code, paths))
    assert codes.count(200) == len(paths), sorted(set(codes))


def test_exhausted_pool_is_503_with_retry_after(tmp_path: Path) -> None:
    with _tiny_pool_registry(tmp_path, 2) as (reg, url):
        _exhaust(reg, url)


def _exhaust(reg: Reg, url: str) -> None:
    import psycopg

    expert = reg.upload_ok(reg.expert_file())
    # Both pooled connections block on a table lock held here, so a third request finds none.
    with psycopg.connect(_libpq_url(url)) as locker:
        locker.execute("LOCK TABLE experts IN ACCESS EXCLUSIVE MODE")
        blocked: list[int] = []
        threads = [
            threading.Thread(
                target=lambda: blocked.append(httpx.get(f"{reg.api}/experts/{expert['id']}", timeout=60).status_code)
            )
            for _ in range(2)
        ]
        for t in threads:
            t.start()
        try:
            _wait_for_lock_waiters(url, 2)
            res = httpx.get(f"{reg.api}/experts/{expert['id']}", timeout=60)
            assert res.status_code == 503, res.text
            assert res.headers["retry-after"] == "1"
            body = error_of(res)
            assert body["error"] == "overloaded" and "CORAL_DB_POOL_SIZE" in body["detail"]
        finally:
            locker.rollback()  # releases the lock: the blocked requests complete
            for t in threads:
                t.join(60)
    assert blocked == [200, 200]
    assert httpx.get(f"{reg.api}/experts/{expert['id']}", timeout=60).status_code == 200
