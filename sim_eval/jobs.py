"""Evaluation jobs: route, merge, roll out seeded episodes in worker processes, post the result.

One job (:func:`run_job`, ``coral-eval run``)::

    load the backbone file, check manager.backbone_hash == --backbone
    experts = --expert IDs, or --all experts of the backbone in the registry
    base    = the backbone alone on every task those experts cover   (same seeds)
    for each expert:
        task      = the suite task whose instruction is the expert's (normalized)
        activate  = ExpertManager.activate(instruction) through a RegistryResolver
                    (the robot's path: route, fetch, verify, restore + merge);
                    if routing picks another expert, the requested one is
                    activated by path and the routing outcome is recorded
        rollouts  = N seeded episodes, split into W batches run by W spawned
                    worker processes (or, with --ray, as Ray tasks on a cluster:
                    sim_eval.ray_pool); each builds its own envs and loads
                    base + expert itself (one torch thread each). Every
                    expert's rollouts are submitted as soon as it is
                    activated, so a large pool is kept busy across experts
        post      = only when all N episodes finished: POST /experts/{id}/evaluations
                    with a job_id derived from (expert sha256, suite, suite
                    version, seeds), so a retried or re-run job records once;
                    registry down -> retries, then the local outbox
                    (`coral-eval flush` posts it later)

Where the base model's numbers go: the registry has no row for a backbone's
own evaluation, so every expert's evaluation carries them in ``details``
(``base_successes``, ``base_success_rate``, ``gain``) next to its own, over
the same seeds; the whole job (base and experts) is also written to a local
JSON result file (``--results``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from manager.errors import BackboneMismatchError, ConfigError, CoralError
from manager.fs import atomic_write
from sim_eval.delivery import deliver, registry_client
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.episodes import EpisodePool, ModelSpec, PendingRollouts, RolloutPool, simulator_version
from sim_eval.outbox import Outbox
from sim_eval.results import ExpertOutcome, JobReport, TaskResult, build_payload
from sim_eval.suites import TaskInfo, find_task, get_suite


# ============================================================================ config
@dataclass
class EvalConfig:
    """One ``coral-eval run``. ``experts=None`` with ``all_experts`` evaluates the backbone's whole library."""

    suite: str = "coral-tabletop"
    backbone: str = ""
    base_model: Path | None = None
    experts: list[int] | None = None
    all_experts: bool = False
    episodes: int = 20
    workers: int = 2
    registry: str = "http://127.0.0.1:8000"
    token: str | None = None
    seed: int = EVAL_SEED_BASE
    execute: int = 4
    results: Path | None = None
    outbox: Path | None = None
    cache_dir: Path | None = None
    #: Each post is tried ``post_attempts`` times, up to ``post_backoff * 2**k`` s apart with jitter (up to
    #: 1+2+4+8 s by default: a registry restart; a ``Retry-After`` is honoured), under that one policy;
    #: ``client_retries`` are the quick retries of the job's other calls (catalog, downloads).
    post_attempts: int = 5
    post_backoff: float = 1.0
    client_retries: int = 1
    route: bool = True
    log: Callable[[str], None] | None = None
    #: Run the episodes as Ray tasks on this cluster (``auto``, ``local``, ``ray://host:port``, ``host:port``;
    #: :mod:`sim_eval.ray_pool`); ``None``: local worker processes. A chunk whose worker died is re-run up to
    #: ``ray_retries`` times (each episode is seeded, so a retry gives the same result).
    ray: str | None = None
    ray_retries: int = 3

    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.episodes)]

    def validate(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"--episodes must be >= 1, got {self.episodes}", field="episodes")
        if self.workers < 0:
            raise ConfigError(f"--workers must be >= 0, got {self.workers}", field="workers")
        if self.ray_retries < 0:
            raise ConfigError(f"ray_retries must be >= 0, got {self.ray_retries}", field="ray_retries")
        if self.seed < EVAL_SEED_BASE:
            raise ConfigError(
                f"--seed {self.seed} lies in the range demonstrations are recorded from",
                field="seed",
                fix=f"Use a seed of at least {EVAL_SEED_BASE}, so no policy is evaluated on its training states.",
            )
        if not self.experts and not self.all_experts:
            raise ConfigError(
                "name the experts to evaluate", field="expert", fix="Pass --expert ID (repeatable) or --all."
            )
        if self.experts and self.all_experts:
            raise ConfigError("--expert and --all exclude each other", field="expert")
        if self.base_model is None:
            raise ConfigError(
                "--base-model is required",
                field="base_model",
                fix="Point it at the backbone checkpoint (coral-eval train-base).",
            )


def make_pool(
    workers: int, ray: str | None = None, *, ray_retries: int = 3, log: Callable[[str], None] | None = None
) -> EpisodePool:
    """Local worker processes, or (``ray``: a cluster address) Ray tasks that run the same batches."""
    if ray is None:
        return RolloutPool(workers)
    from sim_eval.ray_pool import RayPool  # imports ray only here

    return RayPool(ray, workers=workers, max_retries=ray_retries, log=log)


def _activate(
    client: Any, base_model: Any, backbone: str, expert: dict[str, Any], cache_dir: Path | None, *, route: bool
) -> tuple[Path, dict[str, Any]]:
    """Route the expert's instruction as a robot would, merge it once here (validation), return its file.

    The instruction goes through :class:`manager.resolver.RegistryResolver` (catalog,
    router, verified download into the cache) into ``ExpertManager.activate``. The
    router picks the *best* expert of that task; when that is not the expert this job
    evaluates (an older version, say), the requested one is activated by id instead and
    the routing outcome is recorded, so the posted number is always the requested expert's.
    """
    from manager.cache import ExpertCache
    from manager.resolver import RegistryResolver
    from sim_eval.compat import expert_manager

    resolver = RegistryResolver(
        client, ExpertCache(cache_dir), backbone_hash=backbone, progress=False, mark_active=False
    )
    manager = expert_manager(base_model, backbone, resolver)
    routing: dict[str, Any] = {"method": "id"}
    report = None
    if route:
        report = manager.activate(str(expert["task_instruction"]))  # route, fetch, verify, restore + merge
        resolution = report.resolution
        routing = {
            "method": report.method,
            "score": report.score,
            "runner_up": report.runner_up,
            "routed_expert_id": resolution.expert_id if resolution is not None else None,
            "reason": report.reason[:300],
        }
        if report.sha256 != expert["sha256"]:
            routing["note"] = "routing chose another expert (or none); the requested one was activated by id"
            report = None
    if report is None:
        report = manager.activate(str(expert["id"]))
    manager.deactivate()
    if report.path is None or report.sha256 != expert["sha256"]:
        raise ConfigError(
            f"expert {expert['id']} resolved to {report.sha256}, not its sha256 {expert['sha256']}", field="expert"
        )
    return Path(report.path), routing


# ============================================================================ the job
_FAILURES = (CoralError, RuntimeError, BrokenProcessPool)

#: (outcome, expert record, task, its rollouts in flight) of an expert whose rollouts were submitted.
_Submitted = tuple[ExpertOutcome, dict[str, Any], TaskInfo, PendingRollouts]


def run_job(config: EvalConfig, *, pool: EpisodePool | None = None) -> JobReport:
    """Evaluate experts (and the base) and post each complete result; see the module docstring.

    ``pool``: reuse running workers, a :class:`RolloutPool` or a :class:`sim_eval.ray_pool.RayPool`
    (the caller closes it); by default ``config.workers`` are spawned, or Ray tasks are sent to
    ``config.ray``. Each expert's rollouts are submitted right after it is activated, then the
    results are collected, checked and posted in expert order, here on the driver.
    """
    config.validate()
    log = config.log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    started = time.perf_counter()
    suite = get_suite(config.suite)
    base_path, base_model, backbone = _load_base(config)
    client = registry_client(config.registry, config.token, retries=config.client_retries)
    experts = _experts(config, client, backbone, log)
    seeds = config.seeds()
    report = JobReport(
        config={
            "suite": suite.name,
            "suite_version": suite.version,
            "backbone": backbone,
            "episodes": config.episodes,
            "workers": config.workers,
            "seeds": seeds,
            "registry": config.registry,
            "execute": config.execute,
            "simulator_version": simulator_version(),
        }
    )
    outbox = Outbox(config.outbox)
    cache_dir = Path(config.cache_dir) if config.cache_dir else None  # None: the robot's cache (CORAL_CACHE_DIR)
    plan = _task_plan(config, suite, experts, log)
    tasks = sorted({t.name for _, t in plan if t is not None})
    own_pool = pool is None
    pool = pool or make_pool(config.workers, config.ray, ray_retries=config.ray_retries, log=log)
    try:
        base_runs: PendingRollouts | None = None
        if tasks:
            log(f"base model on {len(tasks)} task(s) x {config.episodes} episodes ...")
            base_runs = pool.submit(suite, tasks, seeds, ModelSpec(str(base_path)), execute=config.execute)
        submitted: list[_Submitted] = []
        for expert, info in plan:
            outcome = ExpertOutcome(
                expert_id=int(expert["id"]), instruction=expert["task_instruction"], task=info.name if info else None
            )
            report.experts.append(outcome)
            if info is None:
                outcome.status, outcome.message = "skipped", f"no task of {suite.name} has this instruction"
                continue
            runs = _submit_expert(
                config, pool, suite, outcome, expert, info, (base_path, base_model, backbone), client, cache_dir, log
            )
            if runs is not None:
                submitted.append((outcome, expert, info, runs))
        if base_runs is not None:
            report.base = {t: TaskResult.from_episodes(t, r) for t, r in base_runs.result().items()}
        for item in submitted:
            _collect_and_post(config, suite, item, report, backbone, client, outbox, log)
    finally:
        if own_pool:
            pool.close()
    report.seconds = time.perf_counter() - started
    if config.results:
        atomic_write(config.results, json.dumps(report.to_dict(), indent=2).encode())
    return report


def _load_base(config: EvalConfig) -> tuple[Path, Any, str]:
    """(its path, the loaded base model, its backbone hash), refused if ``--backbone`` names another."""
    from sim_eval.compat import backbone_hash
    from sim_eval.policy import load_policy

    assert config.base_model is not None
    base_path = Path(config.base_model)
    base_model = load_policy(base_path)
    actual = backbone_hash(base_model)
    if config.backbone and actual != config.backbone:
        raise BackboneMismatchError(
            f"{base_path} hashes to {actual}, not the --backbone {config.backbone}",
            field="backbone",
            fix="Pass the checkpoint the experts were trained on, or its hash (`coral backbone-hash FILE`).",
        )
    return base_path, base_model, actual


def _experts(config: EvalConfig, client: Any, backbone: str, log: Callable[[str], None]) -> list[dict[str, Any]]:
    """The registry records of ``--expert`` IDs, or with ``--all`` of every expert of the backbone."""
    if not config.all_experts:
        return [dict(client.get_expert(i)) for i in config.experts or []]
    experts = [dict(e) for e in client.list_experts(backbone_hash=backbone)]
    if not experts:
        log(f"the registry at {config.registry} holds no expert for backbone {backbone[:12]}")
    return experts


def _task_plan(
    config: EvalConfig, suite: Any, experts: list[dict[str, Any]], log: Callable[[str], None]
) -> list[tuple[dict[str, Any], TaskInfo | None]]:
    """Each expert with the suite task of its instruction; with ``--all``, None (skipped) where the suite has none."""
    plan: list[tuple[dict[str, Any], TaskInfo | None]] = []
    for expert in experts:
        try:
            plan.append((expert, find_task(suite, expert["task_instruction"])))
        except ConfigError as exc:
            if not config.all_experts:
                raise
            plan.append((expert, None))
            log(f"expert {expert['id']}: skipped, {exc.message}")
    return plan


def _submit_expert(
    config: EvalConfig,
    pool: EpisodePool,
    suite: Any,
    outcome: ExpertOutcome,
    expert: dict[str, Any],
    info: TaskInfo,
    base: tuple[Path, Any, str],
    client: Any,
    cache_dir: Path | None,
    log: Callable[[str], None],
) -> PendingRollouts | None:
    """Activate the expert (routing recorded in ``outcome``) and submit its rollouts.

    None: it failed (``outcome`` says why)."""
    base_path, base_model, backbone = base
    try:
        path, outcome.routing = _activate(client, base_model, backbone, expert, cache_dir, route=config.route)
        log(
            f"expert {expert['id']}: rolling out {config.episodes} episodes of {info.name} "
            f"({outcome.routing.get('method')})"
        )
        return pool.submit(
            suite, [info.name], config.seeds(), ModelSpec(str(base_path), str(path), backbone), execute=config.execute
        )
    except _FAILURES as exc:  # this expert fails; nothing partial is posted
        _failed(outcome, exc, log)
        return None


def _collect_and_post(
    config: EvalConfig,
    suite: Any,
    item: _Submitted,
    report: JobReport,
    backbone: str,
    client: Any,
    outbox: Outbox,
    log: Callable[[str], None],
) -> None:
    """Wait for one expert's rollouts and post its result, only if every episode finished."""
    outcome, expert, info, runs = item
    try:
        outcome.result = TaskResult.from_episodes(info.name, runs.result()[info.name])
    except _FAILURES as exc:
        _failed(outcome, exc, log)
        return
    if outcome.result.episodes != config.episodes:  # never post a partial result
        outcome.status, outcome.message = "failed", "incomplete rollouts"
        return
    outcome.payload = build_payload(
        suite=suite,
        task=info,
        result=outcome.result,
        expert=expert,
        base=report.base.get(info.name),
        routing=outcome.routing,
        execute=config.execute,
        backbone=backbone,
    )
    deliver(client, config, outbox, outcome, log)


def _failed(outcome: ExpertOutcome, exc: BaseException, log: Callable[[str], None]) -> None:
    outcome.status, outcome.message = "failed", f"{exc.__class__.__name__}: {exc}"
    log(f"expert {outcome.expert_id}: {exc}")


def evaluate_checkpoint(
    checkpoint: str | os.PathLike[str],
    *,
    suite: str = "coral-tabletop",
    tasks: Sequence[str] | None = None,
    episodes: int = 20,
    seed: int = EVAL_SEED_BASE,
    workers: int = 2,
    execute: int = 4,
    expert: str | os.PathLike[str] | None = None,
    backbone_hash: str | None = None,
    pool: EpisodePool | None = None,
    ray: str | None = None,
) -> dict[str, TaskResult]:
    """Local evaluation of one model (a baseline, the base, base + an expert file); nothing is posted.

    ``ray``: run the batches as Ray tasks on that cluster instead (same results for the same ``workers``).
    """
    s = get_suite(suite)
    names = list(tasks) if tasks else [t.name for t in s.tasks()]
    seeds = [seed + i for i in range(episodes)]
    spec = ModelSpec(str(checkpoint), str(expert) if expert else None, backbone_hash)
    own = pool is None
    pool = pool or make_pool(workers, ray)
    try:
        runs = pool.evaluate(s, names, seeds, spec, execute=execute)
    finally:
        if own:
            pool.close()
    return {t: TaskResult.from_episodes(t, r) for t, r in runs.items()}
