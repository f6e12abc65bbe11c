"""The demo's training steps: the base pre-trained and registered, the fine-tuning demonstrations, every approach."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from manager.errors import ConfigError
from sim_eval.demo.config import FAMILIES
from sim_eval.demo.plan import Plan, Timer, Trained


def register_backbone(
    client: Any, url: str, token: str, *, backbone_hash: str, name: str, param_count: int, size_bytes: int
) -> None:
    body = {
        "hash": backbone_hash,
        "name": name,
        "architecture": "sim_eval.policy.CoralPolicy",
        "param_count": param_count,
        "size_bytes": size_bytes,
    }
    register = getattr(client, "register_backbone", None) or getattr(client, "create_backbone", None)
    if register is not None:
        try:
            register(**body)
            return
        except TypeError:
            pass
    import httpx  # the documented API, if this client has no backbone call

    r = httpx.post(f"{url}/api/v1/backbones", json=body, headers={"Authorization": f"Bearer {token}"}, timeout=30)
    if r.status_code not in (200, 201, 409):
        raise ConfigError(f"POST /backbones answered {r.status_code}: {r.text[:300]}", field="backbone")


def pretrain_base(
    work: Path,
    *,
    d_model: int,
    steps: int,
    episodes_per_task: int,
    batch_size: int,
    log: Callable[[str], None] = print,
) -> tuple[Path, Any]:
    """Record the tabletop's pre-training demonstrations and pre-train the base; returns its path and model.

    The tokenizer's vocabulary covers every family's instructions: the base knows the
    words of a door task, as a VLA's language model would, but has never acted on them.
    """
    from sim_eval.demonstrations import record_demos
    from sim_eval.policy import save_policy
    from sim_eval.suites import get_suite
    from sim_eval.train import train_base

    demos = record_demos("coral-tabletop", episodes_per_task=episodes_per_task, seed=0)
    demos.save(work / "pretrain-coral-tabletop.npz")
    words = [t.instruction for f in FAMILIES for t in get_suite(f).tasks()]
    base, res = train_base(demos, steps=steps, batch_size=batch_size, d_model=d_model, vocabulary=words)
    log(f"  base: {len(demos)} samples, loss {res.first_loss:.3f} -> {res.last_loss:.3f} in {res.seconds:.0f}s")
    return save_policy(base, work / "base.safetensors"), base


def record_finetune_demos(plan: Plan) -> dict[str, Path]:
    from sim_eval.demonstrations import record_demos

    demo_paths: dict[str, Path] = {}
    for f in plan.cfg.families:
        d = record_demos(
            f, tasks=plan.tasks[f], episodes_per_task=plan.cfg.episodes_per_task, seed=FAMILIES[f].demo_seed
        )
        demo_paths[f] = d.save(plan.work / f"finetune-{f}.npz")
    return demo_paths


def train_all(plan: Plan, base_path: Path, demo_paths: dict[str, Path], h: str, timer: Timer) -> Trained:
    """Every approach of every family and seed, in worker processes."""
    from sim_eval.comparison import TRAINED, train_approach

    cfg = plan.cfg
    # Longest runs first, so the last one to finish is short.
    jobs = [(f, a, s) for a in ("sequential", "joint", "independent", "coral") for f in cfg.families for s in cfg.seeds]
    trained: Trained = {f: {a: {} for a in TRAINED} for f in cfg.families}
    with ProcessPoolExecutor(max(1, cfg.workers), mp_context=multiprocessing.get_context("spawn")) as trainer:
        futures = {
            (f, a, s): trainer.submit(
                train_approach,
                a,
                f,
                str(base_path),
                str(demo_paths[f]),
                str(plan.work / f),
                plan.tasks[f],
                cfg.settings[f].to_dict(),
                s,
                h,
            )
            for f, a, s in jobs
        }
        for (f, a, s), fut in futures.items():
            trained[f][a][s] = fut.result()
    timer.step(
        f"{len(jobs)} fine-tuning runs ({len(cfg.families)} families x {len(TRAINED)} approaches x "
        f"{len(cfg.seeds)} seeds), {max(1, cfg.workers)} processes"
    )
    return trained
