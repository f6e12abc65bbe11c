"""The demo's results: each family's comparison, the JSON summary of the run, the tables it prints."""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sim_eval.comparison import FamilyResult
from sim_eval.demo.config import FAMILIES
from sim_eval.demo.plan import Outcomes, Plan, Timer, Trained


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def family_results(plan: Plan, base_path: Path, trained: Trained, outcomes: Outcomes) -> dict[str, FamilyResult]:
    from sim_eval.comparison import TRAINED

    cfg = plan.cfg
    families: dict[str, FamilyResult] = {}
    for f in cfg.families:
        tasks = plan.tasks[f]
        base_bytes = base_path.stat().st_size
        size = {a: int(sum(trained[f][a][s]["storage_bytes"] for s in cfg.seeds) / len(cfg.seeds)) for a in TRAINED}
        families[f] = FamilyResult(
            suite=f,
            version=plan.suites[f].version,
            tasks=tasks,
            seeds=list(cfg.seeds),
            episodes_per_seed=cfg.eval_episodes,
            outcomes=outcomes[f],
            storage_bytes={
                "base": base_bytes,
                "independent": size["independent"],
                "joint": size["joint"],
                "sequential": size["sequential"],
                "coral": base_bytes + size["coral"],
            },
            storage_what={
                "base": "one checkpoint",
                "independent": f"{len(tasks)} full checkpoints",
                "joint": "one full checkpoint",
                "sequential": "the final full checkpoint",
                "coral": f"base + {len(tasks)} experts",
            },
            training={a: trained[f][a] for a in TRAINED},
            conflicting=FAMILIES[f].conflicting,
        )
    return families


def build_summary(
    plan: Plan,
    families: dict[str, FamilyResult],
    h: str,
    registry_url: str,
    jobs_posted: dict[str, Any],
    timer: Timer,
) -> dict[str, Any]:
    from sim_eval.demonstrations import EVAL_SEED_BASE

    return {
        "config": plan.cfg.to_dict(),
        "families": {f: r.to_dict() for f, r in families.items()},
        "backbone_hash": h,
        "registry": registry_url,
        "data_dir": str(plan.root),
        "posted": jobs_posted,
        "timings_s": timer.marks,
        "wall_s": timer.total,
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "load_average_end": list(os.getloadavg()),
        "eval_seed_base": EVAL_SEED_BASE,
    }


def write_and_print(
    plan: Plan,
    families: dict[str, FamilyResult],
    summary: dict[str, Any],
    results: Path | None,
    out: Callable[[str], None],
) -> None:
    from manager.fs import atomic_write
    from sim_eval.comparison import format_family

    text = json.dumps(summary, indent=2).encode()
    atomic_write(plan.root / "demo-results.json", text)
    if results is not None:
        atomic_write(results, text)
    for f in plan.cfg.families:
        for line in format_family(families[f]):
            out(line)
    out("")
    load = summary["load_average_end"]
    out(
        f"wall time {summary['wall_s']:.0f}s on {summary['cpus']} CPUs ({summary['cpu']}), load average at the end "
        f"{', '.join(f'{x:.1f}' for x in load)} (1, 5, 15 min)"
    )
