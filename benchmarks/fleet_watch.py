"""A fleet watching a channel: N long-polling robots held by one registry process, and how fast a move reaches them.

One real ``coral serve`` (one worker process, SQLite by default) and, in this process, N watchers on
loopback, each a plain HTTP/1.1 keep-alive connection doing what ``coral-pull sync --channel NAME
--watch`` does: ``GET /api/v1/backbones/{hash}/channels/{name}`` once, then the same with
``If-None-Match: <ETag>`` and ``?wait=S`` in a loop (``registry.channel_watch``). The watchers are
asyncio streams rather than N ``coral-pull`` processes, so that the measuring side is light enough to
share the machine with the server; what the server sees is the same requests.

Measured (the server process, with psutil):

* RSS before any watcher connects, and while all N wait (the difference per watcher);
* CPU of the server while the N wait for ``--hold`` seconds with nothing moving (the cost of holding them);
* for ``--moves`` channel moves (promotions and rollbacks, alternating), each once the fleet has settled
  (every watcher polling again, then ``--settle`` seconds): the time from just before the admin's POST to
  each watcher reading the new state (p50/p99/max over all deliveries), and the server CPU each move
  costs (the POST, waking N, answering N, taking N new polls).

Bounded: every phase has a deadline, and the whole run ``--timeout`` seconds; a watcher that errs or a
move that does not reach everyone within ``--move-timeout`` is reported, and the exit status is 1.

    nice -n 10 .venv/bin/python benchmarks/fleet_watch.py [--clients 1000] [--moves 6] [--hold 30]

Results: ``benchmarks/results/fleet_watch.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.factories import fake_backbone_hash, make_expert_file  # noqa: E402
from tests.support.server import LiveRegistry, TempPostgresDatabase, postgres_available  # noqa: E402

TASK = "put the bowl on the plate"


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))]


class Watcher:
    """One robot: a keep-alive connection long-polling the channel state."""

    def __init__(self, host: str, port: int, path: str, wait: float) -> None:
        self.host, self.port, self.path, self.wait = host, port, path, wait
        self.etag: str | None = None
        self.expert: int | None = None
        self.received: dict[int, float] = {}  # expert id -> monotonic time its state arrived
        self.polls = 0
        self.error: str | None = None
        self.waiting = asyncio.Event()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def _get(self, *, long: bool) -> tuple[int, dict[str, str], bytes]:
        assert self._reader is not None and self._writer is not None
        target = f"{self.path}?wait={self.wait:g}" if long else self.path
        head = f"GET {target} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\nAccept: application/json\r\n"
        if long and self.etag:
            head += f"If-None-Match: {self.etag}\r\n"
        self._writer.write((head + "\r\n").encode())
        await self._writer.drain()
        self.polls += 1
        if long:
            self.waiting.set()
        raw = await self._reader.readuntil(b"\r\n\r\n")
        lines = raw.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:] if line)}
        body = await self._reader.readexactly(int(headers.get("content-length", "0")))
        return status, headers, body

    def _take(self, headers: dict[str, str], body: bytes) -> None:
        state = json.loads(body)
        self.etag = headers.get("etag")
        self.expert = state["entries"][0]["expert"]["id"] if state["entries"] else None
        if self.expert is not None:
            self.received.setdefault(self.expert, time.monotonic())

    async def run(self, stop: asyncio.Event) -> None:
        try:
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
            status, headers, body = await self._get(long=False)
            if status != 200:
                raise RuntimeError(f"first GET answered {status}")
            self._take(headers, body)
            while not stop.is_set():
                status, headers, body = await self._get(long=True)
                if status == 200:
                    received = time.monotonic()
                    self._take(headers, body)
                    assert self.expert is not None
                    self.received[self.expert] = received
                elif status != 304:
                    raise RuntimeError(f"long poll answered {status}: {body[:200]!r}")
        except (OSError, RuntimeError, asyncio.IncompleteReadError, ValueError) as exc:
            if not stop.is_set():
                self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.waiting.set()
            if self._writer is not None:
                self._writer.close()


class Sampler:
    """CPU seconds and RSS of the server process."""

    def __init__(self, pid: int) -> None:
        self.proc = psutil.Process(pid)

    def cpu(self) -> float:
        t = self.proc.cpu_times()
        return float(t.user + t.system)

    def rss(self) -> int:
        return int(self.proc.memory_info().rss)


async def bench(args: argparse.Namespace, live: LiveRegistry, work: Path) -> dict[str, Any]:
    admin = live.headers(live.token("admin"))
    bb = fake_backbone_hash(f"fleet-watch-{uuid.uuid4().hex}")
    sampler = Sampler(int(live.proc.pid))  # type: ignore[union-attr]
    async with httpx.AsyncClient(base_url=live.api, headers=admin, timeout=60) as http:
        assert (await http.post("/backbones", json={"hash": bb, "name": "fleet"})).status_code == 201
        experts = []
        for n in range(2):
            path = make_expert_file(work / f"{n}.safetensors", instruction=TASK, backbone_hash=bb, seed=n)
            r = await http.post("/experts", files={"file": (path.name, path.read_bytes(), "application/octet-stream")})
            assert r.status_code == 201, r.text
            experts.append(r.json()["id"])
        a, b = experts
        r = await http.post("/channels/promote", json={"expert_id": a, "channel": "stable"})
        assert r.status_code == 200, r.text
        channel_path = f"/api/v1/backbones/{bb}/channels/stable"
        for _ in range(20):  # warm the route and the hub, as a running registry is
            assert (await http.get(channel_path.replace("/api/v1", ""))).status_code == 200
        await asyncio.sleep(1.0)
        rss_idle = sampler.rss()

        stop = asyncio.Event()
        watchers = [Watcher("127.0.0.1", live.port, channel_path, args.wait) for _ in range(args.clients)]
        tasks: list[asyncio.Task[None]] = []
        t_connect = time.monotonic()
        for i in range(0, len(watchers), 100):  # connect in waves, as a fleet booting would
            tasks += [asyncio.create_task(w.run(stop)) for w in watchers[i : i + 100]]
            await asyncio.sleep(0.05)
        await asyncio.wait_for(asyncio.gather(*(w.waiting.wait() for w in watchers)), args.phase_timeout)
        connect_seconds = time.monotonic() - t_connect
        await asyncio.sleep(2.0)  # every poll is parked in the hub
        errors = [w.error for w in watchers if w.error]
        rss_holding = sampler.rss()
        cpu0, t0 = sampler.cpu(), time.monotonic()
        polls0 = sum(w.polls for w in watchers)
        await asyncio.sleep(args.hold)
        hold_cpu = (sampler.cpu() - cpu0) / (time.monotonic() - t0)
        hold_polls = sum(w.polls for w in watchers) - polls0

        deliveries: list[float] = []
        per_move: list[dict[str, Any]] = []
        target = a
        for m in range(args.moves):
            target = b if target == a else a
            for w in watchers:
                w.received.pop(target, None)
            cpu_before = sampler.cpu()
            t_move = time.monotonic()
            if m % 2 == 0:
                r = await http.post(
                    "/channels/promote", json={"expert_id": target, "channel": "stable", "reason": f"move {m}"}
                )
            else:
                r = await http.post(
                    "/channels/rollback",
                    json={"backbone_hash": bb, "task_instruction": TASK, "channel": "stable", "reason": f"move {m}"},
                )
            assert r.status_code == 200, r.text
            acked = time.monotonic() - t_move
            deadline = t_move + args.move_timeout
            while time.monotonic() < deadline and sum(1 for w in watchers if target in w.received) < len(watchers):
                await asyncio.sleep(0.01)
            got = [w.received[target] - t_move for w in watchers if target in w.received]
            # Let the fleet settle before the next move (moves are minutes apart in a real fleet): every watcher
            # has sent its next poll, and the server has had time to park them all.
            polled = {id(w): w.polls for w in watchers}
            while time.monotonic() < deadline + args.move_timeout and any(
                w.polls == polled[id(w)] for w in watchers if not w.error
            ):
                await asyncio.sleep(0.05)
            await asyncio.sleep(args.settle)
            per_move.append(
                {
                    "action": "promote" if m % 2 == 0 else "rollback",
                    "reached": len(got),
                    "of": len(watchers),
                    "admin_post_seconds": round(acked, 4),
                    "p50_seconds": round(pct(got, 0.5), 4),
                    "max_seconds": round(max(got), 4) if got else None,
                    "server_cpu_seconds": round(sampler.cpu() - cpu_before, 3),
                }
            )
            deliveries += got
            print(
                f"  move {m + 1}/{args.moves} ({per_move[-1]['action']}): reached {len(got)}/{len(watchers)}, "
                f"p50 {pct(got, 0.5) * 1000:.0f} ms, max {max(got) * 1000 if got else float('nan'):.0f} ms, "
                f"server CPU {per_move[-1]['server_cpu_seconds']:.2f} s",
                flush=True,
            )
        rss_after = sampler.rss()
        stop.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        errors += [w.error for w in watchers if w.error and w.error not in errors]

    reached_all = all(m["reached"] == m["of"] for m in per_move)
    return {
        "clients": args.clients,
        "moves": args.moves,
        "wait_seconds": args.wait,
        "connect_seconds": round(connect_seconds, 2),
        "server_rss_idle_mb": round(rss_idle / 1e6, 1),
        "server_rss_holding_mb": round(rss_holding / 1e6, 1),
        "server_rss_after_moves_mb": round(rss_after / 1e6, 1),
        "rss_per_watcher_kb": round((rss_holding - rss_idle) / max(1, args.clients) / 1e3, 1),
        "hold_seconds": args.hold,
        "server_cpu_while_holding_percent": round(100 * hold_cpu, 2),
        "polls_during_hold": hold_polls,
        "delivery_seconds": {
            "p50": round(pct(deliveries, 0.5), 4),
            "p99": round(pct(deliveries, 0.99), 4),
            "max": round(max(deliveries), 4) if deliveries else None,
            "mean": round(statistics.fmean(deliveries), 4) if deliveries else None,
            "count": len(deliveries),
        },
        "per_move": per_move,
        "reached_all": reached_all,
        "errors": errors[:20],
        "error_count": len(errors),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=1000, help="watching robots (default 1000)")
    ap.add_argument(
        "--moves", type=int, default=6, help="channel moves, promotions and rollbacks alternating (default 6)"
    )
    ap.add_argument(
        "--hold",
        type=float,
        default=30.0,
        help="seconds of holding the watchers with nothing moving; longer than --wait, so every poll expires and is "
        "renewed once (default 30)",
    )
    ap.add_argument(
        "--wait", type=float, default=25.0, help="seconds each long poll asks the server to hold (default 25)"
    )
    ap.add_argument(
        "--settle", type=float, default=3.0, help="seconds between a move's re-polls and the next move (default 3)"
    )
    ap.add_argument("--backend", choices=("sqlite", "postgresql"), default="sqlite")
    ap.add_argument("--move-timeout", type=float, default=30.0, help="a move must reach every watcher within this")
    ap.add_argument(
        "--phase-timeout", type=float, default=120.0, help="connecting every watcher must finish within this"
    )
    ap.add_argument("--timeout", type=float, default=600.0, help="the whole run (default 600 s)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "fleet_watch.json")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory(prefix="coral-fleet-") as tmp:
        work = Path(tmp)
        database_url = None
        pg: TempPostgresDatabase | None = None
        if args.backend == "postgresql":
            if not postgres_available():
                print("PostgreSQL is not reachable at CORAL_TEST_DATABASE_URL", file=sys.stderr)
                return 2
            pg = TempPostgresDatabase()
            database_url = pg.__enter__()
        try:
            with LiveRegistry(work / "data", database_url=database_url, env={"CORAL_LOG_LEVEL": "warning"}) as live:
                print(
                    f"fleet_watch: {args.clients} watchers, {args.moves} moves, backend {args.backend}, "
                    f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs",
                    flush=True,
                )
                t0 = time.monotonic()
                result = asyncio.run(asyncio.wait_for(bench(args, live, work), args.timeout))
        finally:
            if pg is not None:
                pg.__exit__(None, None, None)
    result.update(
        {
            "backend": args.backend,
            "seconds": round(time.monotonic() - t0, 1),
            "load_average_1m_end": round(os.getloadavg()[0], 2),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "note": "watchers and server share the machine; the watchers' own time to read their answers is inside "
            "the delivery times",
        }
    )
    d = result["delivery_seconds"]
    print(
        f"server RSS {result['server_rss_idle_mb']} MB idle -> {result['server_rss_holding_mb']} MB holding "
        f"{args.clients} ({result['rss_per_watcher_kb']} kB each); "
        f"CPU while holding {result['server_cpu_while_holding_percent']}% "
        f"({result['polls_during_hold']} polls in {args.hold:g} s)"
    )
    print(
        f"a move reached every watcher: p50 {d['p50'] * 1000:.0f} ms, p99 {d['p99'] * 1000:.0f} ms, "
        f"max {d['max'] * 1000:.0f} ms "
        f"over {d['count']} deliveries; errors: {result['error_count']}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0 if result["reached_all"] and not result["error_count"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
