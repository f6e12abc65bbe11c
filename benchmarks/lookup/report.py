"""The result document of a run (``benchmarks/results/lookup_scale.json``) and the summary it prints:
rps / p99 per backend, kind and mode, and the ratios against a baseline measured in the same run."""

from __future__ import annotations

import argparse
import os
import platform
import time
from typing import Any

from benchmarks.lookup.backend import QUIET_OTHER_SHARE
from benchmarks.lookup.workload import KINDS


def result_doc(
    args: argparse.Namespace,
    argv: list[str],
    contents: dict[str, Any],
    seed_s: float | None,
    load0: tuple[float, float, float],
    results: list[dict[str, Any]],
) -> dict[str, Any]:
    """Everything a run measured, with the settings, the catalog and the machine it ran on."""
    return {
        "benchmark": "lookup_scale",
        "command": "benchmarks/lookup_scale.py " + " ".join(argv),
        "experts": args.experts,
        "catalog": contents,
        "seeding": (
            "crud.create_backbone/create_expert/create_evaluation/yank_expert in 2,000-upload transactions on the "
            "Alembic schema; no blob files; PostgreSQL: the same rows copied, then VACUUM ANALYZE"
        ),
        "seed_seconds": None if seed_s is None else round(seed_s, 1),
        "server": {
            "workers": args.workers,
            "log_level": "warning",
            "pool": "defaults (CORAL_DB_POOL_SIZE 10, overflow 20)",
        },
        "clients": args.clients,
        "client_processes": args.client_procs,
        "client": "asyncio keep-alive HTTP/1.1, one connection per client, every 10th body checked",
        "seconds_per_phase": args.seconds,
        "repeats": args.repeats,
        "repeat_kept": (
            f"the worst p99 among runs where processes outside the benchmark used < {QUIET_OTHER_SHARE:.0%} "
            "of the CPU; if none, the least disturbed run ('disturbed': true)"
        ),
        "paced_fractions": args.fractions,
        "target": "p99 < 50 ms",
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "loadavg_before": [round(x, 2) for x in load0],
            "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        },
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "results": results,
        "server_env": args.server_env_map,
        "primed": args.prime,
        "prime_seconds": args.prime_seconds if args.prime else None,
        "baseline_env": args.baseline_env_map,
    }


def print_summary(results: list[dict[str, Any]], modes: list[str]) -> None:
    """rps / p99 per backend, kind and mode; with a baseline in the run, the ratios against it."""
    print("\nsummary: rps / p99 ms (target p99 < 50 ms)")
    print(f"  {'backend':<11}{'kind':<10}" + "".join(f"{m:>20}" for m in modes))
    for r in results:
        for kind in KINDS:
            cells = []
            for m in modes:
                ph = r["phases"][kind][m]
                met = "" if kind == "healthz" else (" ok" if ph["p99_under_50ms"] else " no")
                mark = "*" if ph.get("disturbed") else ""
                cells.append(f"{ph['rps']:>8} / {ph['p99_ms']!s:>7}{mark}{met:>3}")
            name = r["backend"] + ("[base]" if r.get("variant") == "baseline" else "")
            print(f"  {name:<11}{kind:<10}" + "".join(f"{c:>20}" for c in cells))
    pairs = [
        (b, r)
        for b in results
        for r in results
        if b.get("variant") == "baseline" and r.get("variant") == "default" and b["backend"] == r["backend"]
    ]
    if pairs:
        print("\nagainst the baseline in this run: rps ratio / p99 ratio (measured / baseline)")
        for b, r in pairs:
            for kind in KINDS:
                cells = []
                for m in modes:
                    x, y = r["phases"][kind][m], b["phases"][kind][m]
                    rps = x["rps"] / y["rps"] if y["rps"] else float("nan")
                    p99 = x["p99_ms"] / y["p99_ms"] if y["p99_ms"] else float("nan")
                    cells.append(f"{rps:>7.2f}x / {p99:>5.2f}x")
                print(f"  {r['backend']:<11}{kind:<10}" + "".join(f"{c:>20}" for c in cells))
    if any(ph.get("disturbed") for r in results for k in KINDS for ph in r["phases"][k].values()):
        print(f"  * every run of that phase shared the machine with other work (>= {QUIET_OTHER_SHARE:.0%} of the CPU)")
