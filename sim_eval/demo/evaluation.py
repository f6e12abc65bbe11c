"""The demo's evaluation: the first seed's experts pushed and run by the evaluation job, everything else locally."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sim_eval.demo.plan import Outcomes, Plan, Timer, Trained


def evaluate_all(
    plan: Plan,
    client: Any,
    registry_url: str,
    token: str,
    base_path: Path,
    h: str,
    trained: Trained,
    timer: Timer,
) -> tuple[Outcomes, dict[str, Any]]:
    """The first seed's experts through the registry and the evaluation job, everything else locally, on one pool."""
    from sim_eval.comparison import APPROACHES
    from sim_eval.jobs import RolloutPool

    cfg = plan.cfg
    pool = RolloutPool(cfg.workers)
    outcomes: Outcomes = {f: {a: {} for a in APPROACHES} for f in cfg.families}
    try:
        expert_ids = push_first_seed(plan, client, h, trained)
        timer.step(f"{sum(len(v) for v in expert_ids.values())} experts of seed {cfg.seeds[0]} pushed")
        jobs_posted = run_eval_jobs(plan, pool, registry_url, token, base_path, h, expert_ids, outcomes)
        timer.step(
            f"evaluation jobs: base + seed-{cfg.seeds[0]} experts x {cfg.eval_episodes} episodes, "
            "posted to the registry"
        )
        pending = evaluate_locally(plan, pool, base_path, h, trained, outcomes)
        timer.step(f"{pending} local evaluations on the same episode seeds per training seed")
    finally:
        pool.close()
    return outcomes, jobs_posted


def push_first_seed(plan: Plan, client: Any, h: str, trained: Trained) -> dict[str, dict[str, int]]:
    """The first seed's experts go to the registry and are evaluated by the evaluation job, the robot's path."""
    first = plan.cfg.seeds[0]
    expert_ids: dict[str, dict[str, int]] = {}
    for f in plan.cfg.families:
        expert_ids[f] = {}
        suite_tasks = plan.suites[f].tasks()
        for t in plan.tasks[f]:
            path = trained[f]["coral"][first]["files"][t]
            instruction = suite_tasks[[x.name for x in suite_tasks].index(t)].instruction
            record = client.push_expert(
                path,
                task_instruction=instruction,
                backbone_hash=h,
                alpha=plan.cfg.settings[f].alpha,
                name=t,
                tags=(f, "demo"),
            )
            expert_ids[f][t] = int(record["id"])
    return expert_ids


def run_eval_jobs(
    plan: Plan,
    pool: Any,
    registry_url: str,
    token: str,
    base_path: Path,
    h: str,
    expert_ids: dict[str, dict[str, int]],
    outcomes: Outcomes,
) -> dict[str, Any]:
    """``coral-eval run`` on each family's pushed experts (route, merge, roll out, post); what each posted."""
    from sim_eval.comparison import episode_seeds
    from sim_eval.jobs import EvalConfig, run_job
    from sim_eval.stats import Rate

    cfg, first = plan.cfg, plan.cfg.seeds[0]
    jobs_posted: dict[str, Any] = {}
    for f in cfg.families:
        job = run_job(
            EvalConfig(
                suite=f,
                backbone=h,
                base_model=base_path,
                experts=list(expert_ids[f].values()),
                episodes=cfg.eval_episodes,
                workers=cfg.workers,
                registry=registry_url,
                token=token,
                seed=episode_seeds(first, cfg.eval_episodes)[0],
                results=plan.root / f"eval-job-{f}.json",
                outbox=plan.root / "eval-outbox.jsonl",
                cache_dir=plan.work / "cache",
                log=lambda _m: None,
            ),
            pool=pool,
        )
        if not job.ok:
            raise RuntimeError(f"the evaluation job failed: {[e.message for e in job.experts if e.status == 'failed']}")
        outcomes[f]["base"][first] = {t: Rate(r.successes, r.episodes) for t, r in job.base.items()}
        outcomes[f]["coral"][first] = {
            e.task: Rate(e.result.successes, e.result.episodes) for e in job.experts if e.task and e.result
        }
        jobs_posted[f] = {e.task: {"expert_id": e.expert_id, "status": e.status} for e in job.experts}
    return jobs_posted


def evaluate_locally(plan: Plan, pool: Any, base_path: Path, h: str, trained: Trained, outcomes: Outcomes) -> int:
    """Everything the evaluation job did not run, on the same episode seeds per training seed; how many runs."""
    from sim_eval.comparison import APPROACHES, episode_seeds, evaluation_plan
    from sim_eval.stats import Rate

    first = plan.cfg.seeds[0]
    pending = []
    for f in plan.cfg.families:
        for a in APPROACHES:
            for s in plan.cfg.seeds:
                if a in ("base", "coral") and s == first:
                    continue
                seeds = episode_seeds(s, plan.cfg.eval_episodes)
                for ts, spec in evaluation_plan(a, trained[f].get(a, {}).get(s), plan.tasks[f], str(base_path), h):
                    pending.append((f, a, s, pool.submit(plan.suites[f], ts, seeds, spec)))
    for f, a, s, runs in pending:
        for t, eps in runs.result().items():
            outcomes[f][a].setdefault(s, {})[t] = Rate(sum(e.success for e in eps), len(eps))
    return len(pending)
