"""Routing evaluation: does an instruction reach the right expert, no expert, or a wrong one?

Four domains, each a catalog of task instructions with hand-written queries
(``manager/data/routing_eval*.json``):

* ``libero``: the 40 LIBERO task instructions; paraphrases and out-of-catalog
  instructions in the splits ``dev``/``test``/``holdout``/``holdout2`` (the lexicon router
  was built on these), ``dev2`` (near-misses with a modifier the catalog never uses) and
  ``holdout3`` (written with the other domains, before the router was changed for them);
* ``tabletop``: coloured blocks pushed/rotated/lifted, a drawer, a sliding door, a light
  bulb and an LED;
* ``kitchen``: household chores;
* ``warehouse``: totes, racks, pallets, shelves, carts and aisles.

Every new domain has a ``dev`` split (tuning is allowed) and a ``holdout`` split (measured
before any change and at the end, never tuned on). A second holdout (``holdout2``; libero
``holdout4``) was written after that final measurement and before the fixes the first
holdout's misses suggested, and is measured before and after them (``--holdout2``). Out-of-catalog rows are near-misses
(another object, colour, size, direction, number or verb) and unrelated commands.

Eleven more files, ``manager/data/routing_holdout_final*.json``, hold 224 rows each for the
same catalogs, written from the catalogs alone by someone who saw neither the router nor any
other row; each is read only by its own option (``--final`` to ``--final11``), measured once,
before the router was changed on its misses.

For a paraphrase the answer is *correct* (its task), *wrong* (another task) or
*abstain*; for an out-of-catalog instruction any match is *wrong*. A wrong expert is the
worst outcome, so the tables lead with it. Compared routers: ours (default options), the
LIBERO lexicon it replaced (``lexicon=Lexicon()``, threshold 0.75), the same embedding
without the word check, plain MiniLM cosine >= 0.85 (without and with a
0.02 margin, no spelling correction) and the reference ``difflib`` router.

    .venv/bin/python benchmarks/routing_eval.py                    # every domain; benchmarks/results/routing_eval.json
    .venv/bin/python benchmarks/routing_eval.py --domain tabletop --split dev --errors
    .venv/bin/python benchmarks/routing_eval.py --holdout          # only the holdout splits
    .venv/bin/python benchmarks/routing_eval.py --sweep            # threshold/margin grid on the dev splits
    .venv/bin/python benchmarks/routing_eval.py --sealed           # only the sealed split (run once, at the end)
    .venv/bin/python benchmarks/routing_eval.py --final            # routing_holdout_final.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final2           # routing_holdout_final2.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final3           # routing_holdout_final3.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final4           # routing_holdout_final4.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final5           # routing_holdout_final5.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final6           # routing_holdout_final6.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final7           # routing_holdout_final7.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final8           # routing_holdout_final8.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final9           # routing_holdout_final9.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final10          # routing_holdout_final10.json (run once)
    .venv/bin/python benchmarks/routing_eval.py --final11          # routing_holdout_final11.json (run once)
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
from manager.router import InstructionRouter, Lexicon, RouteResult  # noqa: E402

DATA_DIR = ROOT / "manager" / "data"
DATA = DATA_DIR / "routing_eval.json"
RESULTS = ROOT / "benchmarks" / "results" / "routing_eval.json"

#: domain -> (data file, its splits in table order, its dev splits, its holdout split)
DOMAINS: dict[str, tuple[Path, tuple[str, ...], tuple[str, ...], str]] = {
    "libero": (
        DATA,
        ("dev", "test", "holdout", "holdout2", "dev2", "holdout3", "holdout4"),
        ("dev", "dev2"),
        "holdout3",
    ),
    "tabletop": (DATA_DIR / "routing_eval_tabletop.json", ("dev", "holdout", "holdout2"), ("dev",), "holdout"),
    "kitchen": (DATA_DIR / "routing_eval_kitchen.json", ("dev", "holdout", "holdout2"), ("dev",), "holdout"),
    "warehouse": (DATA_DIR / "routing_eval_warehouse.json", ("dev", "holdout", "holdout2"), ("dev",), "holdout"),
}
#: The second holdout of each domain: written after the first holdout's final measurement,
#: before the fixes its misses suggested (the first holdout is no longer held out after them).
SECOND_HOLDOUT = {"libero": "holdout4", "tabletop": "holdout2", "kitchen": "holdout2", "warehouse": "holdout2"}


#: Rows written after every other measurement, evaluated once (``--sealed``) and never tuned
#: on: every other use of the data files leaves them out at load time.
SEALED = "sealed"


#: Rows for every domain written from the catalogs alone (by someone who saw neither the
#: router nor any other row), each file before the router changes measured on it; each is
#: run once by its own option (``--final``, ``--final2``, ...), which alone reads it. Each
#: later file was written after the one before was measured.
FINALS: dict[str, Path] = {
    name: DATA_DIR / f"routing_holdout_{name}.json"
    for name in (
        "final",
        "final2",
        "final3",
        "final4",
        "final5",
        "final6",
        "final7",
        "final8",
        "final9",
        "final10",
        "final11",
    )
}


def load_final(dom: str, split: str = "final") -> dict[str, Any]:
    """Domain ``dom``'s catalog with the rows of ``FINALS[split]`` (as split ``split``)."""
    data = json.loads(DOMAINS[dom][0].read_text())
    rows = json.loads(FINALS[split].read_text())["domains"][dom]
    return {
        **data,
        "paraphrases": [{**p, "split": split} for p in rows["paraphrases"]],
        "out_of_catalog": [{**o, "split": split} for o in rows["out_of_catalog"]],
    }


def load_data(path: Path = DATA, *, sealed: bool = False) -> dict[str, Any]:
    """A domain's catalog and rows: without ``sealed``, none of the sealed split's rows."""
    data = json.loads(path.read_text())
    keep = (lambda r: r["split"] == SEALED) if sealed else (lambda r: r["split"] != SEALED)
    return {
        **data,
        "paraphrases": [p for p in data["paraphrases"] if keep(p)],
        "out_of_catalog": [o for o in data["out_of_catalog"] if keep(o)],
    }


def select(data: dict[str, Any], splits: tuple[str, ...] | list[str] | set[str]) -> dict[str, Any]:
    """The data set restricted to some splits."""
    return {
        **data,
        "paraphrases": [p for p in data["paraphrases"] if p["split"] in splits],
        "out_of_catalog": [o for o in data["out_of_catalog"] if o["split"] in splits],
    }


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
            misses.append(
                {
                    "set": "paraphrase",
                    "outcome": outcome,
                    "text": p["text"],
                    "expected": p["expected"],
                    "got": r.instruction,
                    "score": r.score,
                    "reason": r.reason,
                }
            )
    ooc_counts = {"wrong": 0, "abstain": 0}
    for o in ooc:
        r = route(o["text"])
        outcome = "abstain" if r.instruction is None else "wrong"
        ooc_counts[outcome] += 1
        if outcome == "wrong":
            misses.append(
                {
                    "set": "out_of_catalog",
                    "outcome": "wrong",
                    "text": o["text"],
                    "got": r.instruction,
                    "score": r.score,
                    "reason": r.reason,
                }
            )
    n, m = max(1, len(para)), max(1, len(ooc))
    return {
        "paraphrases": {
            "n": len(para),
            "accuracy": counts["correct"] / n,
            "wrong": counts["wrong"] / n,
            "abstain": counts["abstain"] / n,
            "counts": counts,
        },
        "out_of_catalog": {
            "n": len(ooc),
            "wrong": ooc_counts["wrong"] / m,
            "abstain": ooc_counts["abstain"] / m,
            "counts": ooc_counts,
        },
        "wrong_expert_rate": (counts["wrong"] + ooc_counts["wrong"]) / max(1, len(para) + len(ooc)),
        "wrong_experts": counts["wrong"] + ooc_counts["wrong"],
        "misses": misses,
    }


def _pct(x: float) -> str:
    return f"{100 * x:5.1f}%"


def table(rows: list[tuple[str, str, dict[str, Any]]]) -> str:
    head = (
        "| router | split | wrong expert (all) | paraphrase accuracy | paraphrase wrong | paraphrase abstain "
        "| out-of-catalog wrong | out-of-catalog abstain |"
    )
    lines = [head, "|" + "---|" * 8]
    for name, split, r in rows:
        p, o = r["paraphrases"], r["out_of_catalog"]
        lines.append(
            f"| {name} | {split} (n={p['n']}+{o['n']}) | {_pct(r['wrong_expert_rate'])} | {_pct(p['accuracy'])} | "
            f"{_pct(p['wrong'])} | {_pct(p['abstain'])} | {_pct(o['wrong'])} | {_pct(o['abstain'])} |"
        )
    return "\n".join(lines)


def summary_table(rows: list[tuple[str, str, str, dict[str, Any]]]) -> str:
    """One line per (domain, split, router): counts, as the README shows them."""
    lines = [
        "| domain | split | router | paraphrases routed right | wrong experts (paraphrases + out-of-catalog) "
        "| out-of-catalog abstained |",
        "|---|---|---|---|---|---|",
    ]
    for dom, split, name, r in rows:
        p, o = r["paraphrases"], r["out_of_catalog"]
        lines.append(
            f"| {dom} | {split} ({p['n']}+{o['n']}) | {name} | "
            f"{p['counts']['correct']}/{p['n']} ({100 * p['accuracy']:.0f}%) | "
            f"{r['wrong_experts']} ({p['counts']['wrong']} + {o['counts']['wrong']}) of {p['n'] + o['n']} | "
            f"{o['counts']['abstain']}/{o['n']} |"
        )
    return "\n".join(lines)


def routers_for(
    catalog: list[str], threshold: float | None, margin: float | None
) -> list[tuple[str, str, Callable[[str], RouteResult]]]:
    """(short name, long name, route) for every compared router over one catalog."""
    ours = InstructionRouter.from_instructions(catalog, threshold=threshold, margin=margin, cache_dir=False)
    plain = InstructionRouter.from_instructions(
        catalog, threshold=threshold, margin=margin, discriminative=False, cache_dir=False
    )
    minilm = InstructionRouter.from_instructions(
        catalog, threshold=0.85, margin=0.0, discriminative=False, spell_correct=False, cache_dir=False
    )
    minilm_m = InstructionRouter.from_instructions(
        catalog, threshold=0.85, margin=0.02, discriminative=False, spell_correct=False, cache_dir=False
    )
    lexicon = InstructionRouter.from_instructions(
        catalog, threshold=0.75, margin=0.03, lexicon=Lexicon(), cache_dir=False
    )
    base = DifflibRouter.from_instructions(catalog)
    return [
        ("ours", f"ours: InstructionRouter defaults (t={ours.threshold}, m={ours.margin})", ours.route),
        (
            "LIBERO lexicon",
            "the LIBERO lexicon option (lexicon=Lexicon(), t=0.75, m=0.03): the router before",
            lexicon.route,
        ),
        ("ours, no word check", f"same embedding, no word check (t={plain.threshold}, m={plain.margin})", plain.route),
        ("MiniLM >= 0.85", "plain MiniLM cosine >= 0.85", minilm.route),
        ("MiniLM >= 0.85, m 0.02", "plain MiniLM cosine >= 0.85, margin 0.02", minilm_m.route),
        ("difflib >= 0.8", "difflib reference (exact, ratio >= 0.8, else base)", base.route),
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--domain", choices=[*DOMAINS, "all"], default="all")
    ap.add_argument(
        "--threshold", type=float, default=None, help="our cosine threshold (default CORAL_ROUTER_THRESHOLD)"
    )
    ap.add_argument(
        "--margin", type=float, default=None, help="our best-minus-runner-up margin (default CORAL_ROUTER_MARGIN)"
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads (pinned, printed)")
    ap.add_argument("--errors", action="store_true", help="list every wrong or abstained row of our router")
    ap.add_argument(
        "--split", default=None, help="only this split (e.g. dev): in --errors, and the only split evaluated"
    )
    ap.add_argument(
        "--holdout",
        action="store_true",
        help="only each domain's holdout split (measured before tuning and at the end)",
    )
    ap.add_argument("--holdout2", action="store_true", help="only each domain's second holdout split")
    ap.add_argument("--dev", action="store_true", help="only each domain's dev splits (the ones tuning may look at)")
    ap.add_argument(
        "--sealed",
        action="store_true",
        help=f"only each domain's {SEALED!r} split (written last, run once at the end; no other option reads it)",
    )
    for name, path in FINALS.items():
        ap.add_argument(
            f"--{name}",
            action="store_true",
            help=f"only the rows of {path.name} (written from the catalogs alone; run once, at the end)",
        )
    ap.add_argument("--only-ours", action="store_true", help="evaluate our router only (quick dev iterations)")
    ap.add_argument("--sweep", action="store_true", help="grid of threshold x margin on the dev splits")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    if args.sealed and args.out == RESULTS:  # the other splits' results stay where they are
        args.out = RESULTS.with_name("routing_eval_sealed.json")
    final = next((name for name in FINALS if getattr(args, name)), None)
    if final is not None and args.out == RESULTS:
        args.out = RESULTS.with_name(f"routing_eval_{final}.json")

    import torch

    torch.set_num_threads(args.threads)
    domains = list(DOMAINS) if args.domain == "all" else [args.domain]
    print(f"torch threads: {torch.get_num_threads()}; domains: {', '.join(domains)}")

    if args.sweep:
        for dom in domains:
            path, _, dev, _ = DOMAINS[dom]
            data = select(load_data(path), dev)
            catalog = [t["instruction"] for t in data["catalog"]]
            print(f"\n{dom} dev ({'+'.join(dev)}): threshold margin -> wrong experts, paraphrase acc%")
            for th in (0.55, 0.6, 0.65, 0.7, 0.75, 0.8):
                cells = []
                for mg in (0.0, 0.02, 0.03, 0.05):
                    swept = InstructionRouter.from_instructions(catalog, threshold=th, margin=mg, cache_dir=False)
                    res = evaluate(swept.route, data, None)
                    cells.append(f"m{mg:.2f}: {res['wrong_experts']:2d}/{100 * res['paraphrases']['accuracy']:5.1f}")
                print(f"  t{th:.2f}  " + "  ".join(cells))
        return 0

    payload: dict[str, Any] = {
        "command": "python benchmarks/routing_eval.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "torch_threads": torch.get_num_threads(),
        "domains": {},
    }
    summary: list[tuple[str, str, str, dict[str, Any]]] = []
    for dom in domains:
        path, splits, dev_splits, holdout = DOMAINS[dom]
        data = load_final(dom, final) if final is not None else load_data(path, sealed=args.sealed)
        if final is not None:
            splits = (final,)
        elif args.sealed:
            splits = (SEALED,)
        elif args.dev:
            splits = dev_splits
        elif args.holdout2:
            splits = (SECOND_HOLDOUT[dom],)
        elif args.holdout:
            splits = (holdout,)
        elif args.split:
            splits = tuple(s for s in splits if s == args.split)
        catalog = [t["instruction"] for t in data["catalog"]]
        t0 = time.perf_counter()
        routers = routers_for(catalog, args.threshold, args.margin)
        if args.only_ours:
            routers = routers[:1]
        build_s = time.perf_counter() - t0
        ours_route = routers[0][2]
        exact_ok = all(ours_route(c).method == "exact" for c in catalog)
        rows: list[tuple[str, str, dict[str, Any]]] = []
        for short, name, route in routers:
            for split in splits:
                res = evaluate(route, data, split)
                rows.append((name, split, res))
                summary.append((dom, split, short, res))
            if len(splits) > 2:
                rows.append((name, "all", evaluate(route, select(data, splits), None)))
        print(
            f"\n## {dom}: catalog {len(catalog)} instructions, {len(data['paraphrases'])} paraphrases, "
            f"{len(data['out_of_catalog'])} out-of-catalog; routers built in {build_s:.2f}s; "
            "every catalog instruction routes exact: "
            f"{exact_ok}; holdout split: {holdout}\n"
        )
        print(table(rows))
        if args.errors:
            for name, split, r in rows[: len(splits)]:
                if args.split and args.split != split:
                    continue
                print(f"\n### {dom} {name} [{split}]: {len(r['misses'])} misses")
                for m in r["misses"]:
                    score = m["score"] if m["score"] is None else round(m["score"], 3)
                    print(
                        f"  {m['outcome']:7s} {m['set'][:4]} {m['text']!r}\n"
                        f"          -> {m['got']!r} ({score})\n          {m['reason']}"
                    )
        payload["domains"][dom] = {
            "data": str(path.relative_to(ROOT)),
            "holdout_split": holdout,
            "catalog": len(catalog),
            "results": [{"router": n, "split": s, **r} for n, s, r in rows],
        }

    print("\n## summary\n")
    print(summary_table(summary))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=1))
    print(f"\nwrote {args.out.relative_to(ROOT) if args.out.is_relative_to(ROOT) else args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
