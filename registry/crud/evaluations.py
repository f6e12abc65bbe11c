"""Evaluations of experts: idempotent by job id, listed per expert."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from manager.errors import ConflictError
from registry.crud.experts import get_expert
from registry.crud.pages import DEFAULT_LIMIT, check_limit, decode_cursor, encode_cursor
from registry.models import Evaluation
from registry.schemas import EvaluationCreate


def find_evaluation_by_job(session: Session, *, job_id: str) -> Evaluation | None:
    return session.scalar(select(Evaluation).where(Evaluation.job_id == job_id))


def same_evaluation(existing: Evaluation, *, expert_id: int, data: EvaluationCreate) -> bool:
    return (
        existing.expert_id == expert_id
        and existing.suite == data.suite
        and existing.task == data.task
        and existing.episodes == data.episodes
        and existing.successes == data.successes
    )


def create_evaluation(
    session: Session, *, expert_id: int, data: EvaluationCreate, job_id: str, uploader: str | None
) -> tuple[Evaluation, bool]:
    """Record an evaluation (False: this job_id was already recorded, the first record is returned)."""
    expert = get_expert(session, expert_id=expert_id)
    existing = find_evaluation_by_job(session, job_id=job_id)
    if existing is not None:
        if not same_evaluation(existing, expert_id=expert_id, data=data):
            raise ConflictError(
                f"job_id {job_id!r} was already recorded with other results (expert {existing.expert_id}, "
                f"{existing.successes}/{existing.episodes} on {existing.suite}/{existing.task})",
                field="job_id",
                fix="Use a new job_id for a new evaluation run; reuse one only to retry the same post.",
                status_code=409,
            )
        return existing, False
    rate = data.successes / data.episodes
    evaluation = Evaluation(
        expert_id=expert_id,
        suite=data.suite,
        task=data.task,
        episodes=data.episodes,
        successes=data.successes,
        success_rate=rate,
        seeds=list(data.seeds),
        simulator_version=data.simulator_version,
        suite_version=data.suite_version,
        details=dict(data.details),
        job_id=job_id,
        uploader=uploader,
    )
    session.add(evaluation)
    # The newest evaluation is the expert's current quality (see models.Expert.success_rate).
    expert.success_rate = rate
    session.flush()
    return evaluation, True


def list_evaluations(
    session: Session, *, expert_id: int, limit: int = DEFAULT_LIMIT, cursor: str | None = None
) -> tuple[list[Evaluation], int, str | None]:
    """An expert's evaluations, newest first."""
    check_limit(limit)
    get_expert(session, expert_id=expert_id)
    stmt = select(Evaluation).where(Evaluation.expert_id == expert_id)
    if cursor:
        (before,) = decode_cursor(cursor, ["int"])
        stmt = stmt.where(Evaluation.id < before)
    rows = list(session.scalars(stmt.order_by(Evaluation.id.desc()).limit(limit + 1)))
    count = session.scalar(select(func.count(Evaluation.id)).where(Evaluation.expert_id == expert_id)) or 0
    nxt = encode_cursor([rows[limit - 1].id]) if len(rows) > limit else None
    return rows[:limit], count, nxt
