"""Run every benchmark, one subprocess each, and say which finished.

::

    .venv/bin/python benchmarks/run_all.py            # the documented runs (about an hour on 2 cores)
    .venv/bin/python benchmarks/run_all.py --quick    # smoke sizes, results in a temp dir (a few minutes)
    .venv/bin/python benchmarks/run_all.py --only switch routing_eval
    .venv/bin/python benchmarks/run_all.py --list

Each benchmark prints its own table and ratios against the baseline it runs in the same
process; this runner only sequences them (they would fight over the two cores if run side by
side) and ends with one line per benchmark: finished or failed, and how long it took. A full
run writes ``benchmarks/results/*.json`` as each script documents; ``--quick`` sends every
output to a temporary folder, since smoke figures do not belong in the results.
LIBERO's steps benchmark needs ``.venv-libero`` (``scripts/setup_libero.sh``) and is skipped,
with the reason, where it is missing.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Bench:
    name: str
    script: str
    full: tuple[str, ...]
    #: Smoke arguments; ``{out}`` is replaced by a path in the run's temp folder.
    quick: tuple[str, ...]
    needs: str | None = None  # a path (relative to the repository) the benchmark cannot run without


BENCHES: tuple[Bench, ...] = (
    Bench(
        "switch",
        "switch_bench.py",
        ("--threads", "1"),
        ("--quick", "--reps", "3", "--slow-reps", "1", "--out", "{out}"),
    ),
    Bench(
        "router_latency",
        "router_latency.py",
        (),
        ("--sizes", "100", "1000", "--rounds", "1", "--queries", "20", "--out", "{out}"),
    ),
    Bench("routing_eval", "routing_eval.py", (), ("--out", "{out}")),
    Bench("upload_memory", "upload_memory.py", (), ("--size-mb", "64", "--out", "{out}")),
    Bench("lookup_latency", "lookup_latency.py", (), ("--experts", "500", "--requests", "200", "--out", "{out}")),
    Bench("lookup_scale", "lookup_scale.py", ("--prime",), ("--quick", "--backends", "sqlite", "--out", "{out}")),
    Bench("load", "load.py", (), ("--clients", "20", "--seconds", "3", "--backends", "sqlite", "--out", "{out}")),
    Bench(
        "download_vs_nginx",
        "download_vs_nginx.py",
        (),
        ("--seconds", "1", "--rounds", "1", "--clients", "1", "--out", "{out}"),
    ),
    Bench(
        "dashboard_render",
        "dashboard_render.py",
        (),
        ("--experts", "300", "--repeat", "5", "--loads", "1", "--output", "{out}"),
    ),
    Bench("fleet_watch", "fleet_watch.py", (), ("--clients", "50", "--moves", "2", "--hold", "1", "--out", "{out}")),
    # Root, libfiu (fiu-utils) and PostgreSQL's server binaries; it says what is missing and exits 2 without them.
    Bench("faults", "faults.py", (), ("--rounds", "2", "--out", "{out}"), needs="/usr/bin/fiu-run"),
    Bench(
        "libero_steps",
        "libero_steps.py",
        (),
        ("--steps", "20", "--no-episodes", "--out", "{out}"),
        needs=".venv-libero/bin/python",
    ),
)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--quick", action="store_true", help="smoke sizes; outputs to a temp folder, not benchmarks/results"
    )
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these (see --list)")
    ap.add_argument("--list", action="store_true", help="print the benchmarks' names and exit")
    args = ap.parse_args(argv)
    names = {b.name for b in BENCHES}
    if args.list:
        print("\n".join(b.name for b in BENCHES))
        return 0
    unknown = sorted(set(args.only or ()) - names)
    if unknown:
        ap.error(f"unknown benchmark(s) {', '.join(unknown)}; choose from: {', '.join(sorted(names))}")
    chosen = [b for b in BENCHES if not args.only or b.name in args.only]
    tmp = Path(tempfile.mkdtemp(prefix="coral-bench-"))
    outcomes: list[tuple[str, str, float]] = []
    for b in chosen:
        if b.needs and not (REPO / b.needs).exists():
            outcomes.append((b.name, f"skipped: {b.needs} is missing", 0.0))
            continue
        extra = [a.replace("{out}", str(tmp / f"{b.name}.json")) for a in (b.quick if args.quick else b.full)]
        cmd = [sys.executable, str(REPO / "benchmarks" / b.script), *extra]
        print(f"\n=== {b.name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.monotonic()
        rc = subprocess.run(
            cmd, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
        ).returncode
        outcomes.append((b.name, "finished" if rc == 0 else f"failed (exit {rc})", time.monotonic() - t0))
    print("\nbenchmark            outcome                         seconds")
    for name, outcome, secs in outcomes:
        print(f"{name:<20} {outcome:<31} {secs:7.1f}")
    if args.quick:
        print(f"smoke outputs: {tmp}")
    return 1 if any(o.startswith("failed") for _, o, _ in outcomes) else 0


if __name__ == "__main__":
    raise SystemExit(main())
