"""Lookups at scale: ``GET /experts`` on 100,000 experts, SQLite and PostgreSQL, 64 concurrent clients.

**The catalog.** 100,000 experts made by the registry's own code: the schema is
the one ``registry.migrate`` (= ``coral db upgrade``) creates, backbones are
registered with ``crud.create_backbone``, every expert row (and its tag rows) is
inserted by ``crud.create_expert`` — the function the upload path
(``registry.uploads.ingest``) calls — from the metadata a validated upload would
carry (rank, sorted target modules, dtype, tags, default name), evaluations by
``crud.create_evaluation`` (which keeps ``experts.success_rate`` in step), yanks
by ``crud.yank_expert``; in transactions of 2,000 uploads instead of one each,
because 100,000 HTTP uploads on 2 cores take far longer than the lookups they
would let us measure. **No blob files exist**: ``sha256`` and ``size_bytes`` are
made up (sizes as a LoRA of that rank on that backbone would have), so downloads
and ``coral fsck`` would fail; lookups never open a blob. Contents: the 40 LIBERO
task instructions (``sim_eval/data/libero_tasks.json``) x scene variants, on four
backbones of unequal popularity, 1 to 12 versions per (task, backbone), tags
(the LIBERO suite, ``r<rank>``, ``sim``/``real``, some ``curated``/``nightly``),
about 30% evaluated once or twice, 3% yanked.

The catalog is seeded once into a SQLite file under ``--cache-dir`` and reused
(a rerun copies it and migrates the copy to head, so a new migration is tested
on the cached catalog too). PostgreSQL gets a fresh database
(``TempPostgresDatabase``), migrated to head, then the same rows copied table by
table from the SQLite catalog (sequences moved past the ids), then ``VACUUM
ANALYZE`` — what autovacuum does within a minute of a bulk load; SQLite gets no
``ANALYZE`` (the registry never runs it, so its plans are the ones a deployment has).

**The server.** A real ``coral serve --workers 2`` (``tests.support.server.LiveRegistry``)
on loopback, default pool settings, warning-level logs.

**The load.** ``--clients`` keep-alive HTTP/1.1 connections, spread over
``--client-procs`` processes running a minimal asyncio client (~0.1 ms of CPU per
request, measured, a fraction of httpx's), so the 2 cores go to the server. The
connections are opened spread out over half a second: a burst of connects is accepted
by whichever uvicorn worker wakes first, which would then serve most of the load
alone; the split per worker is recorded. Per kind:

* ``healthz``   ``GET /healthz`` (HTTP + framework + ``SELECT 1``): the baseline floor;
* ``exact``     ``GET /api/v1/experts?instruction=<task, retyped>&backbone_hash=H&sort=-version&limit=500``,
                what ``manager.client.RegistryClient.find`` sends (the exact-instruction resolution);
* ``filtered``  ``GET /api/v1/experts?backbone_hash=H&tag=T&sort=S&limit=L`` with S in
                ``-created_at, -success_rate, name`` and L in 20, 50 (first pages: they carry the total ``count``);
* ``cursor``    ``GET /api/v1/experts?backbone_hash=H&limit=100&cursor=C``: keyset pages deep inside a
                backbone's catalog (the walk ``coral-pull sync`` and the resolver's catalog fetch do).

Each kind runs for ``--seconds`` in **closed loop** (every client sends its next
request when the last answer arrived: throughput at saturation, and latency that is
mostly queueing, ≈ clients / rps), then **paced** once per ``--paced-fraction`` (open
loop: the clients together offer that share of the kind's closed-loop rate on a fixed
schedule; a request's latency counts from its scheduled send time, so a stall is not
hidden by the client waiting). On a shared machine ``--repeats N`` runs each phase N
times and reports the worst p99 among the runs during which other processes used
under 10% of the CPU (else the least disturbed run, flagged ``disturbed``); all are
recorded. Every answer's status is checked, every 10th body too (counts
and rows against the catalog). Measured alongside: the client processes' own CPU,
the server's (all uvicorn processes) and PostgreSQL's, the whole machine's busy
share and load average, so the client's share is reported, not assumed.

``--explain`` prints and records the query plans (``EXPLAIN QUERY PLAN`` on SQLite,
``EXPLAIN ANALYZE`` on PostgreSQL) of each kind's SQL, captured from ``crud.list_experts``
itself, and its in-process database time.

    .venv/bin/python benchmarks/lookup_scale.py [--experts 100000] [--clients 64] [--seconds 10]
        [--backends sqlite,postgresql] [--workers 2] [--paced-fraction 0.5,0.25] [--repeats 1]
        [--cache-dir DIR] [--explain | --explain-only] [--quick]

``--quick`` is the smoke size (``--experts 2000 --seconds 2``). Results:
``benchmarks/results/lookup_scale.json`` (``--out``; a ``--quick`` run writes to the
temp folder unless ``--out`` is given).

This file is the entry point (the CLI and the run); its parts are in ``benchmarks/lookup/``: ``catalog.py``,
``workload.py`` (the requests), ``client.py`` (the load), ``phase.py``, ``explain.py``, ``backend.py``, ``report.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.lookup.backend import PRIME_SECONDS, bench_backend, paced_mode  # noqa: E402
from benchmarks.lookup.catalog import cached_catalog, catalog_contents  # noqa: E402
from benchmarks.lookup.report import print_summary, result_doc  # noqa: E402
from benchmarks.lookup.workload import KINDS  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--experts", type=int, default=100_000, help="catalog size (bounded to 1,000,000)")
    ap.add_argument("--clients", type=int, default=64, help="concurrent keep-alive clients (bounded to 1000)")
    ap.add_argument("--client-procs", type=int, default=2, help="client processes the clients are spread over")
    ap.add_argument("--seconds", type=float, default=10.0, help="duration of each phase (bounded to 600)")
    ap.add_argument("--backends", default="sqlite,postgresql")
    ap.add_argument("--workers", type=int, default=2, help="uvicorn workers of `coral serve`")
    ap.add_argument(
        "--paced-fraction",
        default="0.5",
        help="paced runs offer this share of the closed-loop rps (comma-separated for several, e.g. 0.5,0.25)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="run each phase this many times (a shared machine): the worst p99 among runs with under 10%% "
        "of the CPU used by other processes is reported; all are recorded",
    )
    ap.add_argument(
        "--cache-dir",
        type=Path,
        default=Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "coral-bench",
        help="where the seeded catalog is kept between runs",
    )
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--explain", action="store_true", help="record query plans and in-process crud time per kind")
    ap.add_argument("--explain-only", action="store_true", help="the query plans only, no server and no load")
    ap.add_argument("--quick", action="store_true", help="smoke size: --experts 2000 --seconds 2")
    ap.add_argument("--work-dir", type=Path, help="keep data dirs and server logs here (default: a temp dir, removed)")
    ap.add_argument("--out", type=Path)
    ap.add_argument(
        "--writes-per-second",
        type=float,
        default=0.0,
        help="also run each kind closed-loop while evaluations are posted at this rate (each one empties "
        "the page caches)",
    )
    ap.add_argument(
        "--prime",
        action="store_true",
        help="before each kind's phases, --prime-seconds of its own traffic, unmeasured (the steady state of a "
        "read-mostly catalog: queries seen before at this generation; the cache still holds only what fits)",
    )
    ap.add_argument("--prime-seconds", type=float, default=PRIME_SECONDS, help="length of each --prime phase")
    ap.add_argument(
        "--server-env",
        action="append",
        default=[],
        metavar="CORAL_X=V",
        help="environment of the measured `coral serve` (repeat for several)",
    )
    ap.add_argument(
        "--baseline-env",
        action="append",
        default=[],
        metavar="CORAL_X=V",
        help="also measure, first and in the same run, a `coral serve` with these variables (e.g. "
        "CORAL_HTTP_PARSER=h11), and print the ratios against it",
    )
    args = ap.parse_args(argv)

    def env_pairs(items: list[str], flag: str) -> dict[str, str]:
        out = {}
        for item in items:
            key, sep, value = item.partition("=")
            if not sep or not key.startswith("CORAL_"):
                ap.error(f"{flag} {item!r}: give CORAL_NAME=value")
            out[key] = value
        return out

    args.server_env_map = env_pairs(args.server_env, "--server-env")
    args.baseline_env_map = env_pairs(args.baseline_env, "--baseline-env")
    if args.explain_only:
        args.explain = True
    if args.quick:
        args.experts, args.seconds = min(args.experts, 2000), min(args.seconds, 2.0)
    args.experts = max(100, min(args.experts, 1_000_000))
    args.clients = max(1, min(args.clients, 1000))
    args.seconds = max(1.0, min(args.seconds, 600.0))
    args.repeats = max(1, min(args.repeats, 10))
    try:
        args.fractions = [float(f) for f in args.paced_fraction.split(",") if f.strip()]
    except ValueError:
        ap.error(f"--paced-fraction {args.paced_fraction!r}: give numbers in (0, 1], e.g. 0.5,0.25")
    if not args.fractions or not all(0 < f <= 1 for f in args.fractions):
        ap.error(f"--paced-fraction {args.paced_fraction!r}: give numbers in (0, 1], e.g. 0.5,0.25")
    quick_out = Path(tempfile.gettempdir()) / "lookup_scale_quick.json"  # smoke figures do not belong in results/
    out_path = args.out or (quick_out if args.quick else REPO / "benchmarks" / "results" / "lookup_scale.json")
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = set(backends) - {"sqlite", "postgresql"}
    if unknown:
        ap.error(f"unknown backend(s) {sorted(unknown)}: use sqlite and/or postgresql")

    from tests.support.server import postgres_available

    catalog, seed_s = cached_catalog(args.cache_dir, args.experts, args.seed)
    contents = catalog_contents(catalog)
    how = f"seeded in {seed_s:.0f}s" if seed_s else "cached"
    print(
        f"catalog: {catalog} ({how}): {contents['experts']} experts, "
        f"{contents['tasks']} tasks, {contents['evaluations']} evaluations, {contents['yanked']} yanked",
        flush=True,
    )
    load0 = os.getloadavg()
    results = []
    with contextlib.ExitStack() as stack:
        work = args.work_dir or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="coral-lookup-scale-")))
        for backend in backends:
            if backend == "postgresql" and not postgres_available():
                print("postgresql: skipped, the local server is not reachable")
                continue
            print(
                f"\n{backend}: {args.experts} experts, coral serve --workers {args.workers}, {args.clients} clients in "
                f"{args.client_procs} processes, {args.seconds:g}s per phase",
                flush=True,
            )
            print(f"  {'kind':<9}{'mode':<18}{'rps':>8}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}{'errors':>7}")
            if args.baseline_env_map:
                print(f"  baseline: {' '.join(f'{k}={v}' for k, v in args.baseline_env_map.items())}", flush=True)
                results.append(bench_backend(backend, catalog, work, args, args.baseline_env_map, "baseline"))
                print(
                    "  measured: " + (" ".join(f"{k}={v}" for k, v in args.server_env_map.items()) or "defaults"),
                    flush=True,
                )
            results.append(bench_backend(backend, catalog, work, args, args.server_env_map))
    doc = result_doc(args, argv if argv is not None else sys.argv[1:], contents, seed_s, load0, results)
    if args.explain_only:
        return 0
    modes = [
        "closed",
        *(paced_mode(f) for f in args.fractions),
        *(["closed_writes"] if args.writes_per_second > 0 else []),
    ]
    print_summary(results, modes)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"\nwrote {out_path}")
    bad = any(
        ph.get("errors_in_all_repeats", ph["errors"]) for r in results for k in KINDS for ph in r["phases"][k].values()
    )
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
