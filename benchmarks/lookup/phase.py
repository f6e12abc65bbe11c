"""One measured phase: the load run for its seconds, its latencies and errors, and the CPU that the
clients, the server, PostgreSQL and everything else on the machine spent meanwhile."""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from collections import defaultdict
from typing import Any

from benchmarks.lookup.client import ClientPool, Writer


def _cpu_of(procs: list[Any]) -> float:
    """CPU seconds so far of these processes plus their children that have exited (reaped), so that the
    difference of two samples counts short-lived children too (PostgreSQL's parallel workers, closed backends)."""
    import psutil

    total = 0.0
    for p in procs:
        with contextlib.suppress(psutil.Error):
            t = p.cpu_times()
            total += t.user + t.system + t.children_user + t.children_system
    return total


def _tree_cpu(pid: int) -> float:
    """CPU seconds so far of a process and its descendants (``coral serve`` and its uvicorn workers)."""
    import psutil

    try:
        root = psutil.Process(pid)
        return _cpu_of([root, *root.children(recursive=True)])
    except psutil.Error:
        return 0.0


def _postgres_cpu() -> float:
    """CPU seconds so far of the PostgreSQL server (postmaster, backends, workers)."""
    import psutil

    return _cpu_of([p for p in psutil.process_iter(["name"]) if (p.info["name"] or "").startswith("postgres")])


def _connections_per_worker(server_pid: int, port: int) -> list[int]:
    """Established client connections held by each process of the server, most first."""
    import psutil

    counts = []
    try:
        procs = [psutil.Process(server_pid), *psutil.Process(server_pid).children(recursive=True)]
    except psutil.Error:
        return []
    for p in procs:
        with contextlib.suppress(psutil.Error):
            n = sum(
                1
                for c in p.net_connections(kind="tcp")
                if c.laddr and c.laddr.port == port and c.status == "ESTABLISHED"
            )
            if n:
                counts.append(n)
    return sorted(counts, reverse=True)


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, round(q * (len(s) - 1)))] if s else float("nan")


def run_phase(
    pool: ClientPool,
    server_pid: int,
    reqs: list[tuple[str, str, Any]],
    kind: str,
    seconds: float,
    rate: float | None,
    seed: int,
    writer: Writer | None = None,
) -> dict[str, Any]:
    import psutil

    pool.run(reqs, kind, seconds, rate, seed)
    if writer is not None:
        writer.start()
    split = _connections_per_worker(server_pid, pool.port)
    cpu0, srv0, pg0 = psutil.cpu_times(), _tree_cpu(server_pid), _postgres_cpu()
    t0 = time.monotonic()
    results = pool.collect(seconds)
    wall = time.monotonic() - t0
    writes = writer.stop() if writer is not None else None
    cpu1, srv1, pg1 = psutil.cpu_times(), _tree_cpu(server_pid), _postgres_cpu()
    busy = (sum(cpu1) - cpu1.idle - getattr(cpu1, "iowait", 0)) - (sum(cpu0) - cpu0.idle - getattr(cpu0, "iowait", 0))
    elapsed_cpu = sum(cpu1) - sum(cpu0)
    ncpu = os.cpu_count() or 1
    lat: dict[str, list[float]] = defaultdict(list)
    errors: list[str] = []
    for r in results:
        for label, xs in r["lat"].items():
            lat[label] += xs
        errors += r["errors"]
    every = [x for xs in lat.values() for x in xs]
    client_cpu = sum(r["cpu_s"] for r in results)
    span = min(wall, seconds + 0.5)

    def stats(xs: list[float]) -> dict[str, Any]:
        return {
            "requests": len(xs),
            "rps": round(len(xs) / seconds, 1),
            "p50_ms": round(1000 * statistics.median(xs), 2) if xs else None,
            "p95_ms": round(1000 * pct(xs, 0.95), 2) if xs else None,
            "p99_ms": round(1000 * pct(xs, 0.99), 2) if xs else None,
            "max_ms": round(1000 * max(xs), 2) if xs else None,
        }

    res: dict[str, Any] = {
        **stats(every),
        "mode": ("closed" if rate is None else "paced") + ("+writes" if writes is not None else ""),
        **(writes or {}),
        "offered_rps": None if rate is None else round(rate, 1),
        "errors": len(errors),
        "first_errors": errors[:3],
        "checked_bodies": sum(r["checked"] for r in results),
        # Answered from the replica's page cache (registry.catalog_cache), by the X-Coral-Cache header.
        "cache_hit_share": round(sum(r["cache_hits"] for r in results) / max(1, len(every)), 3),
        # How the keep-alive connections landed on the uvicorn worker processes (accepted by whichever woke first).
        "connections_per_worker": split,
        "reconnects": sum(r["reconnects"] for r in results),
        "cpu": {
            "machine_busy_share": round(busy / elapsed_cpu, 3) if elapsed_cpu else None,
            "client_share": round(client_cpu / (span * ncpu), 3),
            "server_share": round((srv1 - srv0) / (span * ncpu), 3),
            "postgres_share": round((pg1 - pg0) / (span * ncpu), 3),
            # Everything else on the machine (other users' work, the kernel's share not charged to us).
            "other_share": round(
                max(0.0, busy / elapsed_cpu - (client_cpu + (srv1 - srv0) + (pg1 - pg0)) / (span * ncpu)), 3
            )
            if elapsed_cpu
            else None,
            "loadavg_1m": round(os.getloadavg()[0], 2),
        },
    }
    if len(lat) > 1:
        res["by_label"] = {label: stats(xs) for label, xs in sorted(lat.items())}
    return res
