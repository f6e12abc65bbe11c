"""Getting results to the registry: post with retries, else queue in the local outbox.

A result is posted only when all its episodes finished, with a job id derived from what
was evaluated, so a retried or re-run job records once; an unreachable registry gets
retries under one :class:`manager.retry.RetryPolicy` (exponential backoff with jitter, the
server's ``Retry-After`` honoured), then the result waits in the outbox
(``coral-eval flush`` posts it later).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from manager.errors import CoralError, RegistryUnavailableError
from sim_eval.outbox import Outbox
from sim_eval.results import ExpertOutcome


class PostSettings(Protocol):
    """Where and how hard to post (an :class:`sim_eval.jobs.EvalConfig` is one)."""

    registry: str
    post_attempts: int
    post_backoff: float


def post_with_retries(
    client: Any, expert_id: int, payload: dict[str, Any], *, attempts: int, backoff: float
) -> dict[str, Any]:
    """POST under a policy of ``attempts`` tries from ``backoff`` s apart, then give up (caller queues it).

    The post goes through a client of the same registry, token and timeout whose retry policy
    is this one, so it is the only policy applied: the job's client keeps its own (quick
    retries, for reads) and they never multiply.
    """
    from manager.client import RegistryClient

    retries = max(0, attempts - 1)
    # The cap is the schedule's last wait, so it bounds a long Retry-After without clipping the backoff.
    with RegistryClient(
        client.url,
        client.token,
        timeout=client.timeout,
        retries=retries,
        backoff=backoff,
        max_backoff=backoff * 2 ** max(0, retries - 1),
    ) as poster:
        return dict(poster.post_evaluation(expert_id, payload))


def registry_client(url: str, token: str | None, *, retries: int | None = None) -> Any:
    from manager.client import RegistryClient

    return RegistryClient(url, token, retries=retries)


def deliver(
    client: Any, config: PostSettings, outbox: Outbox, outcome: ExpertOutcome, log: Callable[[str], None]
) -> None:
    assert outcome.payload is not None and outcome.result is not None
    try:
        post_with_retries(
            client, outcome.expert_id, outcome.payload, attempts=config.post_attempts, backoff=config.post_backoff
        )
    except RegistryUnavailableError as exc:
        outbox.add(
            registry=config.registry,
            expert_id=outcome.expert_id,
            payload=outcome.payload,
            error=str(exc).splitlines()[0],
        )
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
            client = clients[url] = registry_client(url, token)
        return client.post_evaluation(expert_id, payload)

    return Outbox(outbox_path).flush(post, registry=registry)
