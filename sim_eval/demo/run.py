"""``run_demo``: the whole loop, step after step, against a local registry that it starts and stops."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from sim_eval.demo.config import DemoConfig
from sim_eval.demo.evaluation import evaluate_all
from sim_eval.demo.local_registry import LocalRegistry
from sim_eval.demo.plan import Timer, make_plan
from sim_eval.demo.report import build_summary, family_results, write_and_print
from sim_eval.demo.training import pretrain_base, record_finetune_demos, register_backbone, train_all


def run_demo(
    data_dir: Path | None = None,
    *,
    config: DemoConfig | None = None,
    out: Callable[[str], None] = print,
    results: Path | None = None,
) -> dict[str, Any]:
    """Run the whole loop; returns the summary (also written to ``<data_dir>/demo-results.json`` and ``results``)."""
    import torch

    from manager.client import RegistryClient
    from sim_eval.compat import backbone_hash
    from sim_eval.policy import count_parameters

    torch.set_num_threads(1)
    timer = Timer(out)
    plan = make_plan(data_dir, config or DemoConfig())
    cfg = plan.cfg
    out(
        f"coral demo: {', '.join(f'{len(plan.tasks[f])} tasks of {f}' for f in cfg.families)}, training seeds "
        f"{list(cfg.seeds)}, {cfg.eval_episodes} episodes per task and seed; data in {plan.root}"
    )

    registry = LocalRegistry(plan.root / "registry").start()
    try:
        token = registry.token("admin")
        client = RegistryClient(registry.url, token=token)
        timer.step(f"registry up at {registry.url}")

        base_path, base = pretrain_base(
            plan.work,
            d_model=cfg.d_model,
            steps=cfg.base_steps,
            episodes_per_task=cfg.episodes_per_task,
            batch_size=cfg.base_batch_size,
            log=out,
        )
        h = backbone_hash(base)
        register_backbone(
            client,
            registry.url,
            token,
            backbone_hash=h,
            name="coral-demo-base",
            param_count=count_parameters(base),
            size_bytes=base_path.stat().st_size,
        )
        timer.step(f"base pre-trained on coral-tabletop ({count_parameters(base)} params), backbone {h[:12]}")

        demo_paths = record_finetune_demos(plan)
        timer.step(
            "fine-tuning demonstrations recorded ("
            + ", ".join(f"{f}: {cfg.episodes_per_task} episodes x {len(plan.tasks[f])} tasks" for f in cfg.families)
            + ")"
        )

        trained = train_all(plan, base_path, demo_paths, h, timer)
        outcomes, jobs_posted = evaluate_all(plan, client, registry.url, token, base_path, h, trained, timer)
        families = family_results(plan, base_path, trained, outcomes)
        summary = build_summary(plan, families, h, registry.url, jobs_posted, timer)
        write_and_print(plan, families, summary, results, out)
        return summary
    finally:
        registry.stop()
