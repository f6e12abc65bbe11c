"""Routing evaluation: does an instruction reach the right expert, no expert, or a wrong one?

Catalog: the 40 LIBERO task instructions. Queries (``manager/data/routing_eval.json``):
six hand-written paraphrases per task and 64 instructions for tasks the catalog does not
hold (44 hard near-misses with the same objects and another goal, 20 unrelated), each
tagged ``dev`` or ``test``. Thresholds and the lexicon were tuned on ``dev`` only; the
``test`` rows are the held-out figures.

For a paraphrase the answer is *correct* (its task), *wrong* (another task) or
*abstain*; for an out-of-catalog instruction any match is *wrong*. A wrong expert is the
worst outcome, so the table leads with it.

    .venv/bin/python benchmarks/routing_eval.py                 # table + benchmarks/results/routing_eval.json
    .venv/bin/python benchmarks/routing_eval.py --errors        # also list every miss
    .venv/bin/python benchmarks/routing_eval.py --sweep         # threshold/margin grid on dev
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.difflib_router import DifflibRouter  # noqa: E402
from manager.router import InstructionRouter, RouteResult  # noqa: E402

DATA = ROOT / "manager" / "data" / "routing_eval.json"
RESULTS = ROOT / "benchmarks" / "results" / "routing_eval.json"


def load_data(path: Path = DATA) -> dict[str, Any]:
    return json.loads(path.read_text())


def evaluate(route: Callable[[str], RouteResult], data: dict[str, Any], split: str | None) -> dict[str, Any]:
    """Rates for one router on one split (``None``: all rows)."""
    para = [p for p in data["paraphrases"] if split is None or p["split"] == split]
    ooc = [o for o in data["out_of_catalog"] if split is None or o["split"] == split]
    counts = {"correct": 0, "wrong": 0, "abstain": 0}
    misses: list[dict[str, Any]] = []
    for p in para:
        r = route(p["text"])
        outcome = "abstain" if r.instruction is None else ("correct" if r.instruction == p["expected"] else "wrong")
        counts[outcome] += 1
        if outcome != "correct":
            misses.append({"set": "paraphrase", "outcome": outcome, "text": p["text"], "expected": p["expected"], "got": r.instruction,
                           "score": r.score, "reason": r.reason})
    ooc_counts = {"wrong": 0, "abstain": 0}
    for o in ooc:
        r = route(o["text"])
        outcome = "abstain" if r.instruction is None else "wrong"
        ooc_counts[outcome] += 1
        if outcome == "wrong":
            misses.append({"set": "out_of_catalog", "outcome": "wrong", "text": o["text"], "got": r.instruction, "score": r.score,
                           "reason": r.reason})
    n, m = max(1, len(para)), max(1, len(ooc))
    return {
        "paraphrases": {"n": len(para), "accuracy": counts["correct"] / n, "wrong": counts["wrong"] / n, "abstain": counts["abstain"] / n,
                        "counts": counts},
        "out_of_catalog": {"n": len(ooc), "wrong": ooc_counts["wrong"] / m, "abstain": ooc_counts["abstain"] / m, "counts": ooc_counts},
        "wrong_expert_rate": (counts["wrong"] + ooc_counts["wrong"]) / max(1, len(para) + len(ooc)),
        "misses": misses,
    }


def _pct(x: float) -> str:
    return f"{100 * x:5.1f}%"


def table(rows: list[tuple[str, str, dict[str, Any]]]) -> str:
    head = ("| router | split | wrong expert (all) | paraphrase accuracy | paraphrase wrong | paraphrase abstain "
            "| out-of-catalog wrong | out-of-catalog abstain |")
    lines = [head, "|" + "---|" * 8]
    for name, split, r in rows:
        p, o = r["paraphrases"], r["out_of_catalog"]
        lines.append(f"| {name} | {split} (n={p['n']}+{o['n']}) | {_pct(r['wrong_expert_rate'])} | {_pct(p['accuracy'])} | "
                     f"{_pct(p['wrong'])} | {_pct(p['abstain'])} | {_pct(o['wrong'])} | {_pct(o['abstain'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threshold", type=float, default=None, help="cosine threshold (default CORAL_ROUTER_THRESHOLD)")
    ap.add_argument("--margin", type=float, default=None, help="best-minus-runner-up margin (default CORAL_ROUTER_MARGIN)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (pinned, printed)")
    ap.add_argument("--errors", action="store_true", help="list every wrong or abstained row")
    ap.add_argument("--split", choices=["dev", "test", "holdout", "holdout2", "all"], default=None, help="only this split in --errors")
    ap.add_argument("--sweep", action="store_true", help="grid of threshold x margin on the dev split")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    data = load_data()
    catalog = [t["instruction"] for t in data["catalog"]]
    print(f"torch threads: {torch.get_num_threads()}; catalog {len(catalog)} instructions; "
          f"{len(data['paraphrases'])} paraphrases, {len(data['out_of_catalog'])} out-of-catalog")

    if args.sweep:
        for disc in (True, False):
            print(f"\ndiscriminative={disc} (dev split): threshold margin -> wrong%, paraphrase acc%")
            for th in (0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85):
                cells = []
                for mg in (0.0, 0.02, 0.03, 0.05, 0.08):
                    r = InstructionRouter.from_instructions(catalog, threshold=th, margin=mg, discriminative=disc, cache_dir=False)
                    res = evaluate(r.route, data, "dev")
                    cells.append(f"m{mg:.2f}: {100 * res['wrong_expert_rate']:4.1f}/{100 * res['paraphrases']['accuracy']:5.1f}")
                print(f"  t{th:.2f}  " + "  ".join(cells))
        return 0

    t0 = time.perf_counter()
    ours = InstructionRouter.from_instructions(catalog, threshold=args.threshold, margin=args.margin, cache_dir=False)
    build_s = time.perf_counter() - t0
    plain = InstructionRouter.from_instructions(catalog, threshold=args.threshold, margin=args.margin, discriminative=False,
                                                cache_dir=False)
    base = DifflibRouter.from_instructions(catalog)
    routers: list[tuple[str, Callable[[str], RouteResult]]] = [
        (f"embedding + discriminative check (t={ours.threshold}, m={ours.margin})", ours.route),
        (f"embedding only (t={plain.threshold}, m={plain.margin})", plain.route),
        ("difflib reference (exact, ratio >= 0.8)", base.route),
    ]
    exact_ok = all(ours.route(c).method == "exact" for c in catalog)
    rows: list[tuple[str, str, dict[str, Any]]] = []
    for name, route in routers:
        for split in ("dev", "test", "holdout", "holdout2"):
            rows.append((name, split, evaluate(route, data, split)))
        rows.append((name, "all", evaluate(route, data, None)))
    print(f"catalog built in {build_s:.2f}s (model load + 40 embeddings); every catalog instruction routes exact: {exact_ok}\n")
    print(table(rows))

    if args.errors:
        for name, split, r in rows:
            if (args.split or "all") != split:
                continue
            print(f"\n## {name} [{split}]: {len(r['misses'])} misses")
            for m in r["misses"]:
                print(f"  {m['outcome']:7s} {m['set'][:4]} {m['text']!r}\n          -> {m['got']!r} ({m['score'] if m['score'] is None else round(m['score'], 3)})"
                      f"\n          {m['reason']}")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "command": "python benchmarks/routing_eval.py",
        "torch_threads": torch.get_num_threads(),
        "threshold": ours.threshold,
        "margin": ours.margin,
        "results": [{"router": n, "split": s, **{k: v for k, v in r.items() if k != "misses"}, "misses": r["misses"]} for n, s, r in rows],
    }
    args.out.write_text(json.dumps(payload, indent=1))
    print(f"\nwrote {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
