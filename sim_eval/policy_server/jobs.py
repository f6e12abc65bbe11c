"""Evaluation through a policy server: roll out a suite against whatever policy a server runs,
and post the numbers for the expert the server says acted.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from manager.errors import ConfigError, CoralError
from sim_eval.policy_server.client import PolicyClient, ServerChunkPolicy
from sim_eval.policy_server.codec import PROTOCOL

if TYPE_CHECKING:
    from sim_eval.results import ExpertOutcome
    from sim_eval.suites import TaskInfo


@dataclass
class ServerEvalConfig:
    """``coral-eval run --policy-server ws://HOST:PORT``: the server's policy, this process's simulator.

    ``experts``: registry ids to post for (each must be what the server runs for
    its instruction, when the server says); ``None``: every task of ``tasks`` (all
    of the suite's by default), posted for the expert the server reports.
    ``lockstep``: episodes rolled out together (one env each, alive at once).
    """

    suite: str
    server: str
    experts: list[int] | None = None
    tasks: list[str] | None = None
    episodes: int = 20
    seed: int = 0
    execute: int = 4
    registry: str = "http://127.0.0.1:8000"
    token: str | None = None
    results: Path | None = None
    outbox: Path | None = None
    timeout: float = 60.0
    lockstep: int = 8
    env_options: dict[str, Any] | None = None  # passed to suite.make_env (LIBERO: cameras, max_steps)
    post_attempts: int = 5
    post_backoff: float = 1.0
    client_retries: int = 1
    log: Callable[[str], None] | None = None

    def seeds(self) -> list[int]:
        return [self.seed + i for i in range(self.episodes)]


def _identity(policy: ServerChunkPolicy) -> dict[str, Any] | None:
    if len(policy.experts) != 1:
        return None
    return policy.experts[0]


def run_server_job(config: ServerEvalConfig) -> Any:
    """Roll out the suite's tasks against a policy server and post each complete result; returns a ``JobReport``."""
    from sim_eval.delivery import deliver, registry_client
    from sim_eval.jobs import EvalConfig
    from sim_eval.outbox import Outbox
    from sim_eval.results import ExpertOutcome, JobReport
    from sim_eval.suites import get_suite

    if config.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {config.episodes}", field="episodes")
    log = config.log or (lambda msg: print(msg, flush=True))
    started = time.perf_counter()
    suite = get_suite(config.suite)
    client = PolicyClient(config.server, timeout=config.timeout)
    meta = client.connect()
    registry = registry_client(config.registry, config.token, retries=config.client_retries)
    plan = _task_plan(config, suite, registry)
    report = JobReport(
        config={
            "suite": suite.name,
            "suite_version": suite.version,
            "policy_server": config.server,
            "server_metadata": _plain(meta),
            "episodes": config.episodes,
            "seeds": config.seeds(),
            "registry": config.registry,
            "execute": config.execute,
        }
    )
    post_cfg = EvalConfig(
        registry=config.registry, post_attempts=config.post_attempts, post_backoff=config.post_backoff
    )
    outbox = Outbox(config.outbox)
    batch = meta.get("protocol") == PROTOCOL and not getattr(suite, "needs_images", False)
    try:
        for expert, info in plan:
            outcome = ExpertOutcome(
                expert_id=int(expert["id"]) if expert else -1, instruction=info.instruction, task=info.name
            )
            report.experts.append(outcome)
            policy = ServerChunkPolicy(client, batch=batch, adapt=getattr(suite, "server_observation", None))
            if _evaluate_task(config, suite, info, policy, outcome, expert, registry, meta, log):
                deliver(registry, post_cfg, outbox, outcome, log)
    finally:
        client.close()
    report.seconds = time.perf_counter() - started
    if config.results:
        import json

        from manager.fs import atomic_write

        atomic_write(config.results, json.dumps(report.to_dict(), indent=2, default=str).encode())
    return report


def _task_plan(config: ServerEvalConfig, suite: Any, registry: Any) -> list[tuple[dict[str, Any] | None, Any]]:
    """(the named expert's record, or None: whichever the server reports; the suite task) for each task to roll out."""
    from sim_eval.suites import find_task

    if config.experts:
        named = [dict(registry.get_expert(expert_id)) for expert_id in config.experts]
        return [(e, find_task(suite, e["task_instruction"])) for e in named]
    return [(None, find_task(suite, t)) for t in (config.tasks or [t.name for t in suite.tasks()])]


def _evaluate_task(
    config: ServerEvalConfig,
    suite: Any,
    info: TaskInfo,
    policy: ServerChunkPolicy,
    outcome: ExpertOutcome,
    expert: dict[str, Any] | None,
    registry: Any,
    meta: Mapping[str, Any],
    log: Callable[[str], None],
) -> bool:
    """Roll out one task and fill ``outcome``; True when its payload is ready to post (else ``outcome``
    says why not)."""
    from sim_eval.results import TaskResult
    from sim_eval.rollout import rollout

    seeds = config.seeds()
    try:
        log(f"{info.name}: {config.episodes} episodes through {config.server} ...")
        episodes = []
        for i in range(0, len(seeds), max(1, config.lockstep)):
            episodes.extend(
                rollout(
                    suite,
                    info.name,
                    seeds[i : i + config.lockstep],
                    policy,
                    execute=config.execute,
                    env_options=config.env_options,
                )
            )
        outcome.result = TaskResult.from_episodes(info.name, episodes)
    except (CoralError, RuntimeError) as exc:
        outcome.status, outcome.message = "failed", f"{exc.__class__.__name__}: {exc}"
        log(f"{info.name}: {outcome.message}")
        return False
    who = _identity(policy)
    outcome.routing = {"method": "policy-server", "server": config.server, "reported": policy.experts[:4]}
    if who is None:
        outcome.status, outcome.message = "failed", f"the server switched experts within the task: {policy.experts[:4]}"
        return False
    expert = (
        _reported_expert(outcome, who, registry, log) if expert is None else _check_named(outcome, expert, who, log)
    )
    if expert is None:
        return False
    outcome.payload = _payload(config, suite, info, outcome, expert, meta)
    return True


def _reported_expert(
    outcome: ExpertOutcome, who: Mapping[str, Any], registry: Any, log: Callable[[str], None]
) -> dict[str, Any] | None:
    """The registry's record of the expert the server says it ran (no expert was named); None: nothing to post."""
    reported_sha = who.get("expert_sha256")
    if reported_sha is None:
        assert outcome.result is not None
        outcome.status = "skipped"
        outcome.message = (
            "the server reports no expert for this instruction (base model, or it does not say); "
            "name --expert ID to post"
        )
        log(f"{outcome.task}: {outcome.result.successes}/{outcome.result.episodes}, {outcome.message}")
        return None
    if who.get("expert_id") is not None:
        found = [dict(registry.get_expert(int(who["expert_id"])))]
    else:
        found = [dict(e) for e in registry.find_by_sha256(str(reported_sha))]
    expert = found[0] if found else None
    if expert is None or expert.get("sha256") != reported_sha:
        outcome.status, outcome.message = (
            "failed",
            f"the registry holds no expert with the reported sha256 {reported_sha}",
        )
        return None
    outcome.expert_id = int(expert["id"])
    return expert


def _check_named(
    outcome: ExpertOutcome, expert: dict[str, Any], who: Mapping[str, Any], log: Callable[[str], None]
) -> dict[str, Any] | None:
    """``expert`` (named with --expert) if the server ran it, or did not say; None (nothing posted) if it
    ran another."""
    reported_sha = who.get("expert_sha256")
    if reported_sha is not None and reported_sha != expert["sha256"]:
        outcome.status = "failed"
        outcome.message = (
            f"the server ran expert {reported_sha[:12]} for this instruction, "
            f"not expert {expert['id']} ({expert['sha256'][:12]}); nothing posted"
        )
        log(f"{outcome.task}: {outcome.message}")
        return None
    if reported_sha is None and who.get("reports_identity"):
        outcome.status = "failed"
        outcome.message = (
            f"the server ran no expert (the base model) for this instruction, not expert {expert['id']}"
            f" (its router: {who.get('route_reason') or who.get('route_method')}); nothing posted"
        )
        log(f"{outcome.task}: {outcome.message}")
        return None
    if reported_sha is None:
        outcome.routing["note"] = "the server did not report its expert; posted for the named one"
    return expert


def _payload(
    config: ServerEvalConfig,
    suite: Any,
    info: TaskInfo,
    outcome: ExpertOutcome,
    expert: dict[str, Any],
    meta: Mapping[str, Any],
) -> dict[str, Any]:
    from sim_eval.results import build_payload

    assert outcome.result is not None
    payload = build_payload(
        suite=suite,
        task=info,
        result=outcome.result,
        expert=expert,
        base=None,
        routing=outcome.routing,
        execute=config.execute,
        backbone=str(meta.get("backbone_hash") or expert.get("backbone_hash") or ""),
    )
    sim_version = str(getattr(suite, "simulator_version", "") or "")
    if sim_version:
        payload["simulator_version"] = sim_version
        payload["details"].pop("mujoco_version", None)
        payload["details"]["simulator_version"] = sim_version
    payload["details"]["policy_server"] = {
        "url": config.server,
        "protocol": meta.get("protocol"),
        "policy": meta.get("policy"),
    }
    return payload


def _plain(meta: Mapping[str, Any]) -> dict[str, Any]:
    return {str(k): (v if isinstance(v, str | int | float | bool) or v is None else str(v)) for k, v in meta.items()}
