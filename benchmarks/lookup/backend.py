"""Every phase on one backend: the catalog copied (and into PostgreSQL), a real ``coral serve``, the
warm-up, each kind closed-loop, paced and with writes, the repeats kept, the ratios to ``healthz``."""

from __future__ import annotations

import argparse
import contextlib
import shutil
import sqlite3
import time
from pathlib import Path
from typing import Any

from benchmarks.lookup.catalog import copy_sqlite_to
from benchmarks.lookup.client import ClientPool, Writer
from benchmarks.lookup.explain import explain
from benchmarks.lookup.phase import run_phase
from benchmarks.lookup.workload import KINDS, build_requests

PRIME_SECONDS = 10.0
#: With --repeats, a run counts as quiet when processes outside the benchmark used less than this share of the
#: CPU; the worst p99 among quiet runs is reported (conservative), else the least disturbed run, flagged.
QUIET_OTHER_SHARE = 0.10


def bench_backend(
    backend: str,
    catalog: Path,
    work: Path,
    args: argparse.Namespace,
    server_env: dict[str, str] | None = None,
    label: str = "",
) -> dict[str, Any]:
    from registry import migrate
    from tests.support.server import LiveRegistry, TempPostgresDatabase

    data = work / (backend + (f"-{label}" if label else ""))
    data.mkdir(parents=True, exist_ok=True)
    sqlite_file = data / "coral.db"
    shutil.copyfile(catalog, sqlite_file)
    sqlite_url = f"sqlite:///{sqlite_file}"
    migrate.upgrade(sqlite_url)  # the cached catalog may predate a migration
    with contextlib.ExitStack() as stack:
        database_url: str | None = None
        t0 = time.perf_counter()
        if backend == "postgresql":
            database_url = stack.enter_context(TempPostgresDatabase())
            migrate.upgrade(database_url)
            copy_sqlite_to(sqlite_url, database_url)
            print(
                f"  copied the catalog into a fresh PostgreSQL database in {time.perf_counter() - t0:.1f}s", flush=True
            )
        reqs = build_requests(sqlite_url, 4000, args.seed)
        plans = explain(database_url or sqlite_url, reqs) if args.explain else None
        if plans:
            for label, p in plans.items():
                print(f"  {label}: crud.list_experts {p['crud_list_experts_median_ms']} ms in process")
                for q in p["queries"]:
                    print(f"    {q['sql'][:140]}")
                    for line in q["plan"]:
                        print(f"      {line}")
        if args.explain_only:
            return {"backend": backend, "phases": {}, "plans": plans}
        env = {"CORAL_LOG_LEVEL": "warning", **(server_env or {})}
        reg = stack.enter_context(LiveRegistry(data, database_url=database_url, env=env, workers=args.workers))
        server_pid = reg.proc.pid if reg.proc else 0
        pool = ClientPool("127.0.0.1", reg.port, args.clients, args.client_procs)
        stack.callback(pool.close)
        # Warm every worker's pool, statement caches and the page cache.
        run_phase(
            pool,
            server_pid,
            reqs["exact"] + reqs["filtered"] + reqs["cursor"],
            "mixed",
            min(3.0, args.seconds),
            None,
            args.seed,
        )
        phases: dict[str, Any] = {}

        writer = None
        if args.writes_per_second > 0:
            with contextlib.closing(sqlite3.connect(sqlite_file)) as conn:
                live_ids = [i for (i,) in conn.execute("SELECT id FROM experts WHERE NOT yanked")]
            writer = Writer(reg.api, reg.token("write"), live_ids, args.writes_per_second, args.seed)

        def measured(kind: str, rate: float | None, with_writes: bool = False) -> dict[str, Any]:
            """The phase ``--repeats`` times; which run counts: see ``QUIET_OTHER_SHARE``."""
            runs = [
                run_phase(
                    pool,
                    server_pid,
                    reqs[kind],
                    kind,
                    args.seconds,
                    rate,
                    args.seed + i,
                    writer if with_writes else None,
                )
                for i in range(args.repeats)
            ]
            for r in runs:
                mode = ("closed" if rate is None else f"paced at {rate:.0f}/s") + (
                    f"+{r['writes']}w" if with_writes else ""
                )
                print(
                    f"  {kind:<9}{mode:<18}{r['rps']:>8.1f}{r['p50_ms']!s:>9}{r['p95_ms']!s:>9}{r['p99_ms']!s:>9}"
                    f"{r['errors']:>7}   client {r['cpu']['client_share']:.0%} server {r['cpu']['server_share']:.0%}"
                    f" pg {r['cpu']['postgres_share']:.0%} other {r['cpu']['other_share']:.0%}"
                    f" conns/worker {'+'.join(map(str, r['connections_per_worker']))}"
                    f" load {r['cpu']['loadavg_1m']} cache hits {r['cache_hit_share']:.0%}",
                    flush=True,
                )
            # The worst p99 among the runs on a quiet machine (others under QUIET_OTHER_SHARE of the CPU);
            # if none was quiet, the least disturbed one, flagged.
            quiet = [r for r in runs if (r["cpu"]["other_share"] or 0.0) < QUIET_OTHER_SHARE]
            best = dict(
                max(quiet, key=lambda r: r["p99_ms"] or 0.0)
                if quiet
                else min(runs, key=lambda r: r["cpu"]["other_share"] or 0.0)
            )
            best["disturbed"] = not quiet
            if len(runs) > 1:
                best["repeats"] = [
                    {k: r[k] for k in ("rps", "p50_ms", "p95_ms", "p99_ms", "errors")}
                    | {"other_share": r["cpu"]["other_share"]}
                    for r in runs
                ]
                best["errors_in_all_repeats"] = sum(r["errors"] for r in runs)
            return best

        def prime(kind: str) -> dict[str, Any]:
            """``--prime-seconds`` of the kind's own closed-loop traffic, unmeasured, before its phases: the steady
            state of a read-mostly catalog (queries asked before at this generation) instead of first sightings.
            Through the same 64 connections, so both workers' caches warm (each keeps its own)."""
            r = run_phase(pool, server_pid, reqs[kind], kind, args.prime_seconds, None, args.seed + 99)
            return {"requests": r["requests"], "seconds": args.prime_seconds, "cache_hit_share": r["cache_hit_share"]}

        for kind in KINDS:
            if args.prime and kind != "healthz":
                primed = prime(kind)
                print(
                    f"  {kind:<9}primed: {primed['requests']} requests in {primed['seconds']}s, "
                    f"cache hits {primed['cache_hit_share']:.0%}",
                    flush=True,
                )
            closed = measured(kind, None)
            phases[kind] = {"closed": closed}
            for fraction in args.fractions:
                phases[kind][paced_mode(fraction)] = measured(kind, max(1.0, fraction * closed["rps"]))
            if writer is not None:
                phases[kind]["closed_writes"] = measured(kind, None, with_writes=True)
        health = reg.proc is not None and reg.proc.poll() is None
    base = phases["healthz"]
    for kind in KINDS[1:]:
        for mode in phases[kind]:
            r, b = phases[kind][mode], base[mode]
            r["vs_healthz"] = {
                "rps_ratio": round(r["rps"] / b["rps"], 3) if b["rps"] else None,
                "p99_ratio": round(r["p99_ms"] / b["p99_ms"], 2) if b["p99_ms"] else None,
            }
            r["p99_under_50ms"] = bool(r["p99_ms"] is not None and r["p99_ms"] < 50 and r["errors"] == 0)
    return {
        "backend": backend,
        "variant": label or "default",
        "server_env": env,
        "server_alive_after": health,
        "phases": phases,
        "plans": plans,
    }


def paced_mode(fraction: float) -> str:
    return f"paced_{round(100 * fraction)}"
