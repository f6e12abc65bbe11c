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

import hashlib
import json
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from manager.errors import BackboneMismatchError, ConfigError, CoralError, RegistryUnavailableError
from manager.format import atomic_write
from sim_eval.demonstrations import EVAL_SEED_BASE
from sim_eval.outbox import Outbox
from sim_eval.rollout import EpisodeResult, TorchChunkPolicy, rollout
from sim_eval.suites import Suite, TaskInfo, find_task, get_suite

JOB_ID_PREFIX = "coral-eval-v1"
MAX_DETAIL_EPISODES = 2000  # per-episode outcomes kept in details (the registry bounds details at 64 KB)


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
    #: Each post is tried ``post_attempts`` times, ``post_backoff * 2**k`` s apart (1+2+4+8 s by default:
    #: a registry restart), each try with ``client_retries`` quick retries inside the client.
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
            raise ConfigError("name the experts to evaluate", field="expert", fix="Pass --expert ID (repeatable) or --all.")
        if self.experts and self.all_experts:
            raise ConfigError("--expert and --all exclude each other", field="expert")
        if self.base_model is None:
            raise ConfigError("--base-model is required", field="base_model", fix="Point it at the backbone checkpoint (coral-eval train-base).")


def job_id(expert_sha256: str, suite: str, suite_version: str, seeds: Sequence[int]) -> str:
    """Deterministic: the same expert bytes on the same suite version and seeds is the same job."""
    key = json.dumps([expert_sha256, suite, suite_version, [int(s) for s in seeds]], separators=(",", ":"))
    return f"{JOB_ID_PREFIX}-{hashlib.sha256(key.encode()).hexdigest()[:40]}"


def simulator_version() -> str:
    import mujoco

    return f"mujoco {mujoco.__version__}"


# ============================================================================ workers
@dataclass(frozen=True)
class ModelSpec:
    """What a worker loads: a checkpoint, optionally with one expert merged through ExpertManager.

    ``factory`` (``"package.module:function"``) plugs in any other policy without touching
    the runner: the worker calls ``function(spec)`` once and uses the returned
    :class:`sim_eval.rollout.ChunkPolicy` (a policy-server client, say; ``options`` carries
    its settings as ``(key, value)`` pairs, e.g. ``(("url", "ws://host:8000"),)``).
    """

    checkpoint: str
    expert: str | None = None
    backbone_hash: str | None = None
    factory: str | None = None
    options: tuple[tuple[str, str], ...] = ()

    @property
    def key(self) -> tuple[Any, ...]:
        return (self.checkpoint, self.expert, self.factory, self.options)


_WORKER_MODELS: dict[tuple[Any, ...], Any] = {}


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def load_model(spec: ModelSpec) -> Any:
    """The policy of ``spec``: checkpoint, plus the expert restored-and-merged by the merge engine."""
    from sim_eval.policy import load_policy

    model = load_policy(spec.checkpoint)
    if spec.expert is not None:
        from sim_eval.compat import expert_manager

        expert_manager(model, spec.backbone_hash).activate(Path(spec.expert))
    return model


def _policy(spec: ModelSpec) -> Any:
    policy = _WORKER_MODELS.get(spec.key)
    if policy is None:
        if len(_WORKER_MODELS) >= 4:  # a worker sees a few models per job; keep memory flat
            _WORKER_MODELS.clear()
        if spec.factory:
            from sim_eval.suites import _load_target

            policy = _load_target(spec.factory)(spec)  # type: ignore[call-arg]
        else:
            policy = TorchChunkPolicy(load_model(spec))
        _WORKER_MODELS[spec.key] = policy
    return policy


def run_episodes(suite_name: str, task: str, seeds: Sequence[int], spec: ModelSpec, execute: int) -> list[dict[str, Any]]:
    """Worker entry point (module-level so spawn can pickle it)."""
    suite = get_suite(suite_name)
    results = rollout(suite, task, seeds, _policy(spec), execute=execute)
    return [r.to_dict() for r in results]


def split_batches(tasks: Sequence[str], seeds: Sequence[int], workers: int) -> list[tuple[str, list[int]]]:
    """Each task's seeds in ``max(1, workers)`` consecutive batches: the unit a worker (or a Ray task) runs.

    The batches are part of the result, not only of the schedule: the episodes of a
    batch run in lockstep through one batched forward, and a batched forward is not
    bit-identical to smaller ones, so an episode can end a step earlier or later in
    another batch. Every runner therefore splits the same way for the same ``workers``.
    """
    parts = max(1, workers)
    size = max(1, -(-len(seeds) // parts))
    return [(task, [int(s) for s in seeds[i : i + size]]) for task in tasks for i in range(0, len(seeds), size)]


def assemble(
    tasks: Sequence[str], seeds: Sequence[int], parts: Sequence[tuple[str, Sequence[dict[str, Any]]]]
) -> dict[str, list[EpisodeResult]]:
    """Batch results back into one list per task, in episode (seed) order; raises unless every seed ran once."""
    out: dict[str, list[EpisodeResult]] = {t: [] for t in tasks}
    for task, results in parts:
        out[task].extend(EpisodeResult(**r) for r in results)
    order = {int(s): i for i, s in enumerate(seeds)}
    for task in tasks:
        got = sorted(r.seed for r in out[task])
        if got != sorted(int(s) for s in seeds):
            raise RuntimeError(f"task {task}: ran seeds {got[:5]}..., expected {list(seeds)[:5]}...: incomplete result")
        out[task].sort(key=lambda r: order[r.seed])
    return out


class PendingRollouts:
    """Rollouts submitted to a pool; :meth:`result` waits for them (and raises if any batch failed)."""

    def __init__(self, collect: Callable[[], dict[str, list[EpisodeResult]]]) -> None:
        self._collect = collect
        self._result: dict[str, list[EpisodeResult]] | None = None

    def result(self) -> dict[str, list[EpisodeResult]]:
        if self._result is None:
            self._result = self._collect()
        return self._result


class RolloutPool:
    """Spawned worker processes (``workers=0``: in this process, for debugging).

    :class:`sim_eval.ray_pool.RayPool` has the same ``submit``/``evaluate``/``close``
    and runs the same batches as Ray tasks.
    """

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None
        if workers > 0:
            method = "forkserver" if sys.platform.startswith("linux") else "spawn"
            self._pool = ProcessPoolExecutor(
                max_workers=workers, mp_context=multiprocessing.get_context(method), initializer=_worker_init
            )

    def __enter__(self) -> RolloutPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def submit(
        self, suite: Suite, tasks: Sequence[str], seeds: Sequence[int], spec: ModelSpec, *, execute: int = 4
    ) -> PendingRollouts:
        """Start all ``seeds`` on every task (``workers=0``: they run when the result is asked for)."""
        batches = split_batches(tasks, seeds, self.workers)
        pool = self._pool
        if pool is None:
            return PendingRollouts(lambda: assemble(tasks, seeds, [
                (task, run_episodes(suite.name, task, batch, spec, execute)) for task, batch in batches
            ]))
        futures: list[tuple[str, Future[list[dict[str, Any]]]]] = [
            (task, pool.submit(run_episodes, suite.name, task, batch, spec, execute)) for task, batch in batches
        ]
        return PendingRollouts(lambda: assemble(tasks, seeds, [(task, fut.result()) for task, fut in futures]))

    def evaluate(
        self, suite: Suite, tasks: Sequence[str], seeds: Sequence[int], spec: ModelSpec, *, execute: int = 4
    ) -> dict[str, list[EpisodeResult]]:
        """All ``seeds`` on every task; raises if any episode batch failed (nothing partial is returned)."""
        return self.submit(suite, tasks, seeds, spec, execute=execute).result()


class EpisodePool(Protocol):
    """What runs a job's rollouts: :class:`RolloutPool` (processes here) or :class:`sim_eval.ray_pool.RayPool`."""

    def submit(
        self, suite: Suite, tasks: Sequence[str], seeds: Sequence[int], spec: ModelSpec, *, execute: int = 4
    ) -> PendingRollouts: ...

    def evaluate(
        self, suite: Suite, tasks: Sequence[str], seeds: Sequence[int], spec: ModelSpec, *, execute: int = 4
    ) -> dict[str, list[EpisodeResult]]: ...

    def close(self) -> None: ...


def make_pool(
    workers: int, ray: str | None = None, *, ray_retries: int = 3, log: Callable[[str], None] | None = None
) -> EpisodePool:
    """Local worker processes, or (``ray``: a cluster address) Ray tasks that run the same batches."""
    if ray is None:
        return RolloutPool(workers)
    from sim_eval.ray_pool import RayPool  # imports ray only here

    return RayPool(ray, workers=workers, max_retries=ray_retries, log=log)


# ============================================================================ results
@dataclass
class TaskResult:
    task: str
    episodes: int
    successes: int
    seeds: list[int]
    outcomes: list[bool]
    steps: list[int]

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes

    @classmethod
    def from_episodes(cls, task: str, episodes: Sequence[EpisodeResult]) -> TaskResult:
        return cls(
            task=task,
            episodes=len(episodes),
            successes=sum(e.success for e in episodes),
            seeds=[e.seed for e in episodes],
            outcomes=[e.success for e in episodes],
            steps=[e.steps for e in episodes],
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "success_rate": self.success_rate}


@dataclass
class ExpertOutcome:
    expert_id: int
    instruction: str
    task: str | None
    result: TaskResult | None = None
    payload: dict[str, Any] | None = None
    status: str = "pending"  # posted | duplicate | queued | skipped | failed
    message: str = ""
    routing: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "expert_id": self.expert_id, "instruction": self.instruction, "task": self.task,
            "result": self.result.to_dict() if self.result else None, "status": self.status,
            "message": self.message, "routing": self.routing, "job_id": (self.payload or {}).get("job_id"),
        }


@dataclass
class JobReport:
    config: dict[str, Any]
    base: dict[str, TaskResult] = field(default_factory=dict)
    experts: list[ExpertOutcome] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(e.status in ("posted", "duplicate", "queued", "skipped") for e in self.experts)

    def to_dict(self) -> dict[str, Any]:
        return {
            "config": self.config,
            "base": {t: r.to_dict() for t, r in self.base.items()},
            "experts": [e.to_dict() for e in self.experts],
            "seconds": self.seconds,
        }


def build_payload(
    *, suite: Suite, task: TaskInfo, result: TaskResult, expert: dict[str, Any], base: TaskResult | None,
    routing: dict[str, Any], execute: int, backbone: str,
) -> dict[str, Any]:
    """The body of ``POST /experts/{id}/evaluations`` (the registry's EvaluationCreate)."""
    import mujoco

    details: dict[str, Any] = {
        "mujoco_version": mujoco.__version__,
        "suite_version": suite.version,
        "instruction": task.instruction,
        "expert_sha256": expert["sha256"],
        "backbone_hash": backbone,
        "max_steps": task.max_steps,
        "execute_horizon": execute,
        "routing": routing,
        "python": platform.python_version(),
    }
    if len(result.outcomes) <= MAX_DETAIL_EPISODES:
        details["outcomes"] = [int(o) for o in result.outcomes]
        details["episode_steps"] = result.steps
    if base is not None:
        details.update(
            base_episodes=base.episodes,
            base_successes=base.successes,
            base_success_rate=base.success_rate,
            gain=result.success_rate - base.success_rate,
        )
    return {
        "suite": suite.name,
        "task": task.name,
        "episodes": result.episodes,
        "successes": result.successes,
        "success_rate": result.success_rate,
        "seeds": result.seeds,
        "simulator_version": simulator_version(),
        "suite_version": suite.version,
        "details": details,
        "job_id": job_id(expert["sha256"], suite.name, suite.version, result.seeds),
    }


# ============================================================================ registry glue
def post_with_retries(client: Any, expert_id: int, payload: dict[str, Any], *, attempts: int, backoff: float) -> dict[str, Any]:
    """POST; on an unreachable registry try again with exponential backoff, then give up (caller queues it)."""
    delay = backoff
    for attempt in range(1, attempts + 1):
        try:
            return dict(client.post_evaluation(expert_id, payload))
        except RegistryUnavailableError:
            if attempt == attempts:
                raise
            time.sleep(delay)
            delay *= 2
    raise AssertionError("unreachable")


def _client(url: str, token: str | None, *, retries: int | None = None) -> Any:
    from manager.client import RegistryClient

    return RegistryClient(url, token, retries=retries)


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

    resolver = RegistryResolver(client, ExpertCache(cache_dir), backbone_hash=backbone, progress=False, mark_active=False)
    manager = expert_manager(base_model, backbone, resolver)
    routing: dict[str, Any] = {"method": "id"}
    report = None
    if route:
        report = manager.activate(str(expert["task_instruction"]))  # route, fetch, verify, restore + merge
        resolution = report.resolution
        routing = {
            "method": report.method, "score": report.score, "runner_up": report.runner_up,
            "routed_expert_id": resolution.expert_id if resolution is not None else None, "reason": report.reason[:300],
        }
        if report.sha256 != expert["sha256"]:
            routing["note"] = "routing chose another expert (or none); the requested one was activated by id"
            report = None
    if report is None:
        report = manager.activate(str(expert["id"]))
    manager.deactivate()
    if report.path is None or report.sha256 != expert["sha256"]:
        raise ConfigError(f"expert {expert['id']} resolved to {report.sha256}, not its sha256 {expert['sha256']}", field="expert")
    return Path(report.path), routing


# ============================================================================ the job
def run_job(config: EvalConfig, *, pool: EpisodePool | None = None) -> JobReport:
    """Evaluate experts (and the base) and post each complete result; see the module docstring.

    ``pool``: reuse running workers, a :class:`RolloutPool` or a :class:`sim_eval.ray_pool.RayPool`
    (the caller closes it); by default ``config.workers`` are spawned, or Ray tasks are sent to
    ``config.ray``. Each expert's rollouts are submitted right after it is activated, then the
    results are collected, checked and posted in expert order, here on the driver.
    """
    from sim_eval.compat import backbone_hash
    from sim_eval.policy import load_policy

    config.validate()
    log = config.log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    started = time.perf_counter()
    suite = get_suite(config.suite)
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
    backbone = actual
    client = _client(config.registry, config.token, retries=config.client_retries)
    if config.all_experts:
        experts = [dict(e) for e in client.list_experts(backbone_hash=backbone)]
        if not experts:
            log(f"the registry at {config.registry} holds no expert for backbone {backbone[:12]}")
    else:
        experts = [dict(client.get_expert(i)) for i in config.experts or []]
    seeds = config.seeds()
    report = JobReport(config={
        "suite": suite.name, "suite_version": suite.version, "backbone": backbone, "episodes": config.episodes,
        "workers": config.workers, "seeds": seeds, "registry": config.registry, "execute": config.execute,
        "simulator_version": simulator_version(),
    })
    outbox = Outbox(config.outbox)
    cache_dir = Path(config.cache_dir) if config.cache_dir else None  # None: the robot's cache (CORAL_CACHE_DIR)

    plan: list[tuple[dict[str, Any], TaskInfo | None]] = []
    for expert in experts:
        try:
            plan.append((expert, find_task(suite, expert["task_instruction"])))
        except ConfigError as exc:
            if not config.all_experts:
                raise
            plan.append((expert, None))
            log(f"expert {expert['id']}: skipped, {exc.message}")
    tasks = sorted({t.name for _, t in plan if t is not None})
    own_pool = pool is None
    pool = pool or make_pool(config.workers, config.ray, ray_retries=config.ray_retries, log=log)
    failures = (CoralError, RuntimeError, BrokenProcessPool)
    try:
        base_runs: PendingRollouts | None = None
        if tasks:
            log(f"base model on {len(tasks)} task(s) x {config.episodes} episodes ...")
            base_runs = pool.submit(suite, tasks, seeds, ModelSpec(str(base_path)), execute=config.execute)
        submitted: list[tuple[ExpertOutcome, dict[str, Any], TaskInfo, PendingRollouts]] = []
        for expert, info in plan:
            outcome = ExpertOutcome(expert_id=int(expert["id"]), instruction=expert["task_instruction"], task=info.name if info else None)
            report.experts.append(outcome)
            if info is None:
                outcome.status, outcome.message = "skipped", f"no task of {suite.name} has this instruction"
                continue
            try:
                path, outcome.routing = _activate(client, base_model, backbone, expert, cache_dir, route=config.route)
                log(f"expert {expert['id']}: rolling out {config.episodes} episodes of {info.name} ({outcome.routing.get('method')})")
                runs = pool.submit(suite, [info.name], seeds, ModelSpec(str(base_path), str(path), backbone), execute=config.execute)
            except failures as exc:  # this expert fails; nothing partial is posted
                _failed(outcome, exc, log)
                continue
            submitted.append((outcome, expert, info, runs))
        if base_runs is not None:
            report.base = {t: TaskResult.from_episodes(t, r) for t, r in base_runs.result().items()}
        for outcome, expert, info, runs in submitted:
            try:
                outcome.result = TaskResult.from_episodes(info.name, runs.result()[info.name])
            except failures as exc:
                _failed(outcome, exc, log)
                continue
            if outcome.result.episodes != config.episodes:  # never post a partial result
                outcome.status, outcome.message = "failed", "incomplete rollouts"
                continue
            outcome.payload = build_payload(
                suite=suite, task=info, result=outcome.result, expert=expert, base=report.base.get(info.name),
                routing=outcome.routing, execute=config.execute, backbone=backbone,
            )
            _deliver(client, config, outbox, outcome, log)
    finally:
        if own_pool:
            pool.close()
    report.seconds = time.perf_counter() - started
    if config.results:
        atomic_write(config.results, json.dumps(report.to_dict(), indent=2).encode())
    return report


def _failed(outcome: ExpertOutcome, exc: BaseException, log: Callable[[str], None]) -> None:
    outcome.status, outcome.message = "failed", f"{exc.__class__.__name__}: {exc}"
    log(f"expert {outcome.expert_id}: {exc}")


def _deliver(client: Any, config: EvalConfig, outbox: Outbox, outcome: ExpertOutcome, log: Callable[[str], None]) -> None:
    assert outcome.payload is not None and outcome.result is not None
    try:
        post_with_retries(client, outcome.expert_id, outcome.payload, attempts=config.post_attempts, backoff=config.post_backoff)
    except RegistryUnavailableError as exc:
        outbox.add(registry=config.registry, expert_id=outcome.expert_id, payload=outcome.payload, error=str(exc).splitlines()[0])
        outcome.status = "queued"
        outcome.message = f"registry unreachable; queued in {outbox.path} (post later: coral-eval flush)"
        log(f"expert {outcome.expert_id}: {outcome.message}")
        return
    except CoralError as exc:
        outcome.status, outcome.message = "failed", str(exc)
        log(f"expert {outcome.expert_id}: the registry refused the result: {exc}")
        return
    outcome.status = "posted"
    log(f"expert {outcome.expert_id} {outcome.task}: {outcome.result.successes}/{outcome.result.episodes} posted")


def flush_outbox(outbox_path: Path | None, *, token: str | None, registry: str | None = None) -> Any:
    """Post every queued result (``coral-eval flush``)."""
    clients: dict[str, Any] = {}

    def post(url: str, expert_id: int, payload: dict[str, Any]) -> Any:
        client = clients.get(url)
        if client is None:
            client = clients[url] = _client(url, token)
        return client.post_evaluation(expert_id, payload)

    return Outbox(outbox_path).flush(post, registry=registry)


def evaluate_checkpoint(
    checkpoint: str | os.PathLike[str], *, suite: str = "coral-tabletop", tasks: Sequence[str] | None = None,
    episodes: int = 20, seed: int = EVAL_SEED_BASE, workers: int = 2, execute: int = 4,
    expert: str | os.PathLike[str] | None = None, backbone_hash: str | None = None, pool: EpisodePool | None = None,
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


def mean_rate(results: dict[str, TaskResult]) -> float:
    return float(np.mean([r.success_rate for r in results.values()])) if results else float("nan")
