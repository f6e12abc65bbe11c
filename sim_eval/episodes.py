"""Episodes: the unit of work of an evaluation, and the pools of workers that run them.

A :class:`ModelSpec` names a checkpoint (plus an expert file); :func:`run_episodes` rolls
out seeded episodes of one task in a worker (one torch thread, the model loaded once per
worker); :func:`split_batches` and :func:`assemble` cut a job into batches and put their
results back in seed order, so any number of workers gives the same result.
:class:`RolloutPool` runs batches in local processes; :class:`sim_eval.ray_pool.RayPool`
runs the same batches as Ray tasks.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from sim_eval.rollout import EpisodeResult, TorchChunkPolicy, rollout
from sim_eval.suites import Suite, get_suite


def simulator_version() -> str:
    import mujoco

    return f"mujoco {mujoco.__version__}"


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


def init_worker() -> None:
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


def run_episodes(
    suite_name: str, task: str, seeds: Sequence[int], spec: ModelSpec, execute: int
) -> list[dict[str, Any]]:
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
                max_workers=workers, mp_context=multiprocessing.get_context(method), initializer=init_worker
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
            return PendingRollouts(
                lambda: assemble(
                    tasks,
                    seeds,
                    [(task, run_episodes(suite.name, task, batch, spec, execute)) for task, batch in batches],
                )
            )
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
