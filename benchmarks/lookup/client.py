"""The load: ``ClientPool`` (processes of minimal asyncio keep-alive HTTP/1.1 readers, so the cores go to
the server) and ``Writer`` (evaluations posted through the API at a steady rate while a phase runs)."""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import random
import threading
import time
import uuid
from collections import defaultdict
from typing import Any

from benchmarks.lookup.workload import check_body

CHECK_EVERY = 10
OPEN_SPREAD_S = 0.5  # each client process opens its connections over this long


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
            self.writer.write(
                f"GET {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nAccept: application/json\r\n\r\n".encode()
            )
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


async def _client_loop(
    conn: Connection,
    reqs: list[tuple[str, str, Any]],
    kind: str,
    start: float,
    seconds: float,
    interval: float | None,
    offset: float,
    rng: random.Random,
    out: dict[str, Any],
) -> None:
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

    async def phase(
        reqs: list[tuple[str, str, Any]], kind: str, seconds: float, rate: float | None, seed: int
    ) -> dict[str, Any]:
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
        await asyncio.gather(
            *(
                _client_loop(
                    c,
                    reqs,
                    kind,
                    start,
                    seconds,
                    interval,
                    0.0 if interval is None else (first_client + k) * interval / total_clients,
                    random.Random(rng.random()),
                    out,
                )
                for k, c in enumerate(conns)
            )
        )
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

    def run(self, reqs: list[tuple[str, str, Any]], kind: str, seconds: float, rate: float | None, seed: int) -> None:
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
                body = {
                    "suite": "bench",
                    "task": "bench",
                    "episodes": episodes,
                    "successes": self.rng.randrange(episodes + 1),
                    "job_id": uuid.uuid4().hex,
                }
                try:
                    r = client.post(f"{self.api}/experts/{expert_id}/evaluations", json=body)
                    if r.status_code == 201:
                        self.done += 1
                    else:
                        self.errors.append(f"{r.status_code} {r.text[:200]}")
                except httpx.HTTPError as exc:
                    self.errors.append(repr(exc))
                self._stop.wait(max(0.0, due - time.monotonic()))
