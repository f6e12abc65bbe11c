"""Router latency: exact match and embedding fallback over catalogs of 100, 1,000 and 10,000 experts.

Catalogs are synthetic instructions built from LIBERO's vocabulary (objects, places,
verbs, spatial relations), so they look like a real library grown 250 times. For each
size it times, in this process and with a pinned torch thread count:

* ``exact``: ``route()`` on catalog instructions with case and punctuation changed;
* ``embedding``: ``route()`` on paraphrases (not exact), i.e. query embedding + one
  matrix-vector product + the discriminative check (query cache off); also the query
  embedding alone, the router without the word check, and the same queries repeated
  (answered from the router's query-embedding cache);
* ``difflib``: the reference router (exact, then ``SequenceMatcher`` >= 0.8) on the same
  paraphrases: the baseline of the ratio printed;
* catalog build: cold (embed every instruction) and warm (from the on-disk embedding
  cache, as a robot boots the second time).

Target: embedding fallback median under 20 ms at 10,000.

    .venv/bin/python benchmarks/router_latency.py [--threads 1] [--queries 200]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.difflib_router import DifflibRouter  # noqa: E402
from manager.router import EmbeddingStore, InstructionRouter, get_encoder  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "router_latency.json"

COLORS = ["black", "white", "red", "yellow and white", "blue", "green", "wooden", "small", "large", "metal"]
OBJECTS = [
    "bowl",
    "plate",
    "mug",
    "moka pot",
    "wine bottle",
    "cream cheese box",
    "alphabet soup",
    "tomato sauce",
    "ketchup",
    "butter",
    "milk",
    "orange juice",
    "salad dressing",
    "bbq sauce",
    "chocolate pudding",
    "book",
    "ramekin",
    "cookie box",
    "frying pan",
    "kettle",
    "spoon",
    "cup",
    "basket",
    "caddy",
    "towel",
    "sponge",
]
PLACES = [
    "on the plate",
    "on the stove",
    "in the basket",
    "on the rack",
    "on top of the cabinet",
    "in the top drawer",
    "in the bottom drawer",
    "in the middle drawer",
    "in the microwave",
    "in the back compartment of the caddy",
    "on the left plate",
    "on the right plate",
    "next to the plate",
    "to the right of the plate",
    "on the shelf",
    "in the sink",
    "on the tray",
    "in the front compartment of the caddy",
]
SOURCES = [
    "next to the plate",
    "next to the ramekin",
    "next to the cookie box",
    "on the stove",
    "on the cookie box",
    "on the ramekin",
    "between the plate and the ramekin",
    "from table center",
    "on the wooden cabinet",
    "in the top drawer of the wooden cabinet",
    "on the tray",
    "near the sink",
]
FURNITURE = ["cabinet", "wooden cabinet", "dresser", "desk", "counter"]
APPLIANCES = ["stove", "microwave", "oven", "toaster", "faucet", "light"]


def synthetic_catalog(n: int, seed: int = 0) -> list[str]:
    """``n`` distinct LIBERO-style instructions."""
    rng = random.Random(seed)
    out: dict[str, None] = {}
    while len(out) < n:
        kind = rng.randrange(6)
        c, o, p = rng.choice(COLORS), rng.choice(OBJECTS), rng.choice(PLACES)
        if kind == 0:
            s = f"pick up the {c} {o} {rng.choice(SOURCES)} and place it {p}"
        elif kind == 1:
            s = f"put the {c} {o} {p}"
        elif kind == 2:
            a, b = rng.sample(OBJECTS, 2)
            s = f"put both the {a} and the {b} {p}"
        elif kind == 3:
            s = (
                f"{rng.choice(['open', 'close'])} the {rng.choice(['top', 'middle', 'bottom'])} "
                f"drawer of the {rng.choice(FURNITURE)}"
            )
            if rng.random() < 0.7:
                s += f" and put the {c} {o} inside"
        elif kind == 4:
            s = f"turn {rng.choice(['on', 'off'])} the {rng.choice(APPLIANCES)} and put the {o} {p}"
        else:
            s = (
                f"push the {c} {o} to the {rng.choice(['front', 'back', 'left', 'right'])} "
                f"of the {rng.choice(APPLIANCES + FURNITURE)}"
            )
        out[s] = None
    return list(out)


def paraphrase(text: str, rng: random.Random) -> str:
    """A non-exact variant: synonyms, politeness, dropped articles (what a person says)."""
    swaps = [
        ("pick up", "grab"),
        ("place it", "put it"),
        ("put the", "place the"),
        ("next to", "beside"),
        ("open", "pull open"),
    ]
    t = text
    for a, b in rng.sample(swaps, 2):
        t = t.replace(a, b, 1)
    if rng.random() < 0.5:
        t = "please " + t
    if rng.random() < 0.5:
        t = t.replace(" the ", " ", 1)
    return t if t != text else t + " now"


def timed(fn: Any, items: list[str]) -> list[float]:
    out = []
    for x in items:
        t0 = time.perf_counter()
        fn(x)
        out.append((time.perf_counter() - t0) * 1000)
    return out


def stats_ms(xs: list[float]) -> dict[str, float]:
    xs = sorted(xs)
    return {
        "median_ms": round(statistics.median(xs), 3),
        "p99_ms": round(xs[min(len(xs) - 1, int(0.99 * len(xs)))], 3),
        "mean_ms": round(statistics.fmean(xs), 3),
        "n": len(xs),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (pinned and printed)")
    ap.add_argument("--queries", type=int, default=100, help="embedding-fallback queries per size and round")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved timing rounds per size")
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, threads pinned to {torch.get_num_threads()}; "
        f"{platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs; model all-MiniLM-L6-v2 (packaged)"
    )
    t0 = time.perf_counter()
    enc = get_encoder(None)
    load_s = time.perf_counter() - t0
    print(
        f"model load {load_s:.2f}s; load average {os.getloadavg()[0]:.2f} "
        "(this machine is shared: medians move with it)"
    )
    rng = random.Random(1)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as emb_dir:
        for n in args.sizes:
            catalog = synthetic_catalog(n)
            EmbeddingStore._memory.clear()
            t0 = time.perf_counter()
            router = InstructionRouter.from_instructions(catalog, encoder=enc, cache_dir=emb_dir)
            cold = time.perf_counter() - t0
            EmbeddingStore._memory.clear()
            t0 = time.perf_counter()
            router = InstructionRouter.from_instructions(catalog, encoder=enc, cache_dir=emb_dir)
            warm = time.perf_counter() - t0
            assert router.embedded_count == 0
            exact_q = [rng.choice(catalog).upper() + "." for _ in range(1000)]
            para_q = [paraphrase(rng.choice(catalog), rng) for _ in range(args.queries)]
            for q in para_q[:5]:  # warm-up
                router.route(q)
            exact = stats_ms(timed(router.route, exact_q))
            assert all(router.route(q).method == "exact" for q in exact_q[:50])
            router = InstructionRouter.from_instructions(catalog, encoder=enc, cache_dir=emb_dir, query_cache_size=0)
            plain_router = InstructionRouter.from_instructions(
                catalog, encoder=enc, cache_dir=emb_dir, discriminative=False, query_cache_size=0
            )
            for q in para_q[:5]:  # warm-up (no query cache: every query below pays its forward pass)
                router.route(q)
                plain_router.route(q)
            # The three variants are timed query by query, interleaved, in several rounds, so
            # they see the same background load; each round's median is kept too.
            variants = {
                "embedding": router.route,
                "embedding_no_check": plain_router.route,
                "query_encode": lambda q: enc.encode([q]),
            }
            samples: dict[str, list[float]] = {k: [] for k in variants}
            round_medians: dict[str, list[float]] = {k: [] for k in variants}
            for rnd in range(args.rounds):
                order = para_q[:]
                random.Random(rnd).shuffle(order)
                this: dict[str, list[float]] = {k: [] for k in variants}
                for i, q in enumerate(order):
                    names = list(variants)
                    names = names[i % 3 :] + names[: i % 3]
                    for name in names:
                        t1 = time.perf_counter()
                        variants[name](q)
                        this[name].append((time.perf_counter() - t1) * 1000)
                for k, xs in this.items():
                    samples[k].extend(xs)
                    round_medians[k].append(statistics.median(xs))
            emb, plain, encode = (
                dict(stats_ms(samples[k]), best_round_median_ms=round(min(round_medians[k]), 3))
                for k in ("embedding", "embedding_no_check", "query_encode")
            )
            cached_router = InstructionRouter.from_instructions(catalog, encoder=enc, cache_dir=emb_dir)
            for q in para_q:
                cached_router.route(q)
            repeat = stats_ms(timed(cached_router.route, para_q))  # the same instructions again
            base = DifflibRouter.from_instructions(catalog)
            base_q = para_q[: max(5, min(len(para_q), 50_000 // n))]
            difflib_ms = stats_ms(timed(base.route, base_q))
            row = {
                "catalog": n,
                "build_cold_s": round(cold, 2),
                "build_warm_s": round(warm, 3),
                "exact": exact,
                "embedding": emb,
                "embedding_repeated_query": repeat,
                "embedding_no_check": plain,
                "query_encode": encode,
                "difflib": difflib_ms,
                "embedding_vs_difflib_median": round(difflib_ms["median_ms"] / emb["median_ms"], 2),
            }
            rows.append(row)
            print(
                f"  {n:>6}: built cold {cold:.2f}s, warm {warm:.3f}s; exact {exact['median_ms']:.3f} ms; "
                f"embedding {emb['median_ms']:.2f} ms (p99 {emb['p99_ms']:.2f}, "
                f"best round {emb['best_round_median_ms']:.2f}); "
                f"difflib {difflib_ms['median_ms']:.2f} ms; load {os.getloadavg()[0]:.2f}"
            )

    print(
        "\n| catalog | exact median / p99 (ms) | embedding fallback median / p99 (ms) [best round] "
        "| query embedding alone, median (ms) "
        "| embedding, no word check, median (ms) | repeated query median (ms) | difflib reference median (ms) "
        "| difflib / embedding "
        "| catalog build cold / warm (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['catalog']:,} | {r['exact']['median_ms']:.3f} / {r['exact']['p99_ms']:.3f} | "
            f"{r['embedding']['median_ms']:.2f} / {r['embedding']['p99_ms']:.2f} "
            f"[{r['embedding']['best_round_median_ms']:.2f}] | "
            f"{r['query_encode']['median_ms']:.2f} | "
            f"{r['embedding_no_check']['median_ms']:.2f} | {r['embedding_repeated_query']['median_ms']:.3f} | "
            f"{r['difflib']['median_ms']:.2f} | {r['embedding_vs_difflib_median']:.2f}x | "
            f"{r['build_cold_s']:.2f} / {r['build_warm_s']:.3f} |"
        )
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    big = max(rows, key=lambda r: r["catalog"])
    ok = big["embedding"]["median_ms"] < 20.0
    print(
        f"\ntarget: embedding fallback median < 20 ms at {big['catalog']:,}: {big['embedding']['median_ms']:.2f} ms -> "
        f"{'met' if ok else 'NOT met'}"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "command": "python benchmarks/router_latency.py",
                "torch_threads": torch.get_num_threads(),
                "cpus": os.cpu_count(),
                "load_average_end": round(os.getloadavg()[0], 2),
                "model_load_s": round(load_s, 2),
                "rows": rows,
                "target_median_ms": 20.0,
                "target_met": ok,
            },
            indent=1,
        )
    )
    print(f"wrote {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
