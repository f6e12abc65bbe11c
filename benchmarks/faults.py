"""Fault benchmark: every storage, database, network and cache fault, many rounds each, on both backends.

::

    nice -n 10 .venv/bin/python benchmarks/faults.py                    # 100 rounds per fault, both backends
    .venv/bin/python benchmarks/faults.py --rounds 5 --backends sqlite-local --only disk_full db_locked
    .venv/bin/python benchmarks/faults.py --list

Needs root (tmpfs mounts), Debian's ``fiu-utils`` (libfiu), PostgreSQL's server binaries for a throwaway
``pg_ctl`` cluster, and moto; everything listens on 127.0.0.1. One registry per backend (``sqlite-local``:
SQLite + a blob folder; ``postgresql-s3``: PostgreSQL + moto's S3 behind a fault proxy), its data dir on a
tmpfs, ``coral serve`` under ``fiu-run -x``; the faults run one after another against it
(``tests/reliability/fault_scenarios.py`` defines each round; the fault suite runs the same rounds, fewer).

For each fault the table gives: rounds, requests sent, the answers seen by status (``reset``/``cut``/
``timeout``: the client saw the connection fail, as the fault intends), acknowledged writes (uploads and
evaluation posts answered 2xx, and cache blobs committed), *lost* (acknowledged, then missing, damaged or
recorded twice), *orphaned* (blobs without a row, temp files, upload intents, unfinished multipart uploads,
cache reservations left once the registry is quiet), *corrupt served* (bytes a client received and used
that do not hash to their sha256), *undocumented* (an answer that is not a documented 4xx/5xx with a
message saying what to do: 503 needs ``Retry-After``, 507 the bytes needed and free), and the time from
lifting the fault to the first success (median / p95 / max). Targets: 0 lost, 0 orphaned, 0 corrupt
served, 0 undocumented. Results go to ``benchmarks/results/faults.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("OMP_NUM_THREADS", "1")

from tests.reliability import fault_scenarios as fs  # noqa: E402
from tests.reliability import faultkit  # noqa: E402

DEFAULT_OUT = REPO / "benchmarks" / "results" / "faults.json"


def _fmt_statuses(statuses: dict[str, int]) -> str:
    return ", ".join(f"{k}: {v}" for k, v in sorted(statuses.items(), key=lambda kv: (-kv[1], kv[0])))


def _fmt_recover(r: dict[str, Any]) -> str:
    if r.get("median") is None:
        return "-"
    return f"{r['median']:.2f} / {r['p95']:.2f} / {r['max']:.2f}"


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| fault | backend | rounds | requests | answers seen | acknowledged writes | lost | orphaned | "
        "corrupt served | undocumented | recover s (median / p95 / max) |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        lines.append(
            f"| {r['fault']} | {r['backend']} | {r['rounds']} | {r['requests']} | {_fmt_statuses(r['statuses'])} | "
            f"{r['acknowledged_writes']} | {r['lost']} | {r['orphaned']} | {r['corrupt_served']} | "
            f"{r['undocumented']} | {_fmt_recover(r['recover_s'])} |"
        )
    return "\n".join(lines)


def check_prerequisites(backends: list[str]) -> list[str]:
    missing = []
    if not faultkit.can_mount_tmpfs():
        missing.append("root and `mount -t tmpfs` (the data dirs live on small tmpfs filesystems)")
    if not faultkit.fiu_available():
        missing.append("libfiu: apt-get install fiu-utils libfiu-dev")
    if fs.POSTGRESQL_S3 in backends and not faultkit.pg_cluster_available():
        missing.append("PostgreSQL's server binaries (/usr/lib/postgresql/*/bin) and runuser")
    return missing


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=100, help="rounds per fault and backend (default 100)")
    ap.add_argument("--backends", nargs="+", choices=fs.BACKENDS, default=list(fs.BACKENDS))
    ap.add_argument("--only", nargs="+", choices=sorted(fs.FAULTS), help="run only these faults")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tmpfs", default="768m", help="size of the registry's data-dir tmpfs (default 768m)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--list", action="store_true", help="list the faults and exit")
    args = ap.parse_args(argv)

    if args.list:
        for f in fs.FAULTS.values():
            print(f"{f.name:16} {', '.join(f.backends):28} {f.what}")
        return 0
    missing = check_prerequisites(args.backends)
    if missing:
        print("faults.py cannot run here; it needs:\n  " + "\n  ".join(missing), file=sys.stderr)
        return 2

    chosen = [f for f in fs.FAULTS.values() if args.only is None or f.name in args.only]
    rows: list[dict[str, Any]] = []
    started = time.time()
    for backend in args.backends:
        faults = [f for f in chosen if backend in f.backends]
        if not faults:
            continue
        workdir = Path(tempfile.mkdtemp(prefix=f"coral-faults-bench-{backend}-"))
        try:
            t0 = time.monotonic()
            with fs.backend_stack(workdir, backend, tmpfs_size=args.tmpfs) as st:
                print(f"{backend}: registry up in {time.monotonic() - t0:.1f}s ({st.live.url})", flush=True)
                for fault in faults:
                    tally = fs.run_rounds(st, fault, args.rounds, seed=args.seed)
                    row = tally.to_dict()
                    row["what"] = fault.what
                    rows.append(row)
                    print(
                        f"  {fault.name:16} {row['rounds']} rounds in {row['seconds']:.0f}s: lost {row['lost']}, "
                        f"orphaned {row['orphaned']}, corrupt {row['corrupt_served']}, undocumented "
                        f"{row['undocumented']}; {_fmt_statuses(row['statuses'])}",
                        flush=True,
                    )
                    _write(args, rows, started, partial=True)
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
    print()
    print(table(rows))
    met = all(
        r["lost"] == 0 and r["orphaned"] == 0 and r["corrupt_served"] == 0 and r["undocumented"] == 0 for r in rows
    )
    print(f"\ntargets (0 lost, 0 orphaned, 0 corrupt served, 0 undocumented): {'met' if met else 'NOT met'}")
    _write(args, rows, started, partial=False)
    print(f"results: {args.out}")
    return 0 if met else 1


def _write(args: argparse.Namespace, rows: list[dict[str, Any]], started: float, *, partial: bool) -> None:
    met = all(
        r["lost"] == 0 and r["orphaned"] == 0 and r["corrupt_served"] == 0 and r["undocumented"] == 0 for r in rows
    )
    doc = {
        "benchmark": "faults",
        "command": "benchmarks/faults.py " + " ".join(sys.argv[1:]),
        "complete": not partial,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
        "wall_s": round(time.time() - started, 1),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_avg_at_end": os.getloadavg()},
        "rounds_per_fault": args.rounds,
        "targets": {"lost": 0, "orphaned": 0, "corrupt_served": 0, "undocumented": 0},
        "met": met,
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    raise SystemExit(main())
